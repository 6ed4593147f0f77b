"""Phase I over a family of looks: the abstractor of a look-conditioned core (``model.look_dim``).

The family's frames are pose-paired: transition i of every look is the source's transition i
rendered in that look (data.replay_transitions). A sample is one pose p seen in two looks m and
m'; each look's head comes from the look vector of a frame q drawn uniformly from the same look
(q = p only one time in N, so the vector can hardly carry the pose, and one frame is what a new
look will give at test time; drawing q != p always would change every published family core):

    s_m = E(x_m(q)),  z_m ~ F_m(x_m(p)),  z_m' ~ F_m'(x_m'(p))
    L = Σ_{m, m'} [ ||G_m(z_m) - x_m(p)||² + w_KL KL_m ]                       (eq. 4, per look)
        + w_T [ ||G_m'(z_m) - x_m'(p)||² + ||G_m(z_m') - x_m(p)||² ] / 2       (translation)
        + w_A ||μ_m - μ_m'||²   (or w_A InfoNCE(μ_m, μ_m'), ``align: contrastive | cosine``)
        + w_P [ ||R μ_m - π(p)||² + ||R μ_m' - π(p)||² ] / 2                         (pose)

The translation term asks the shared latent to hold what two looks of one pose share (the
geometry) and the head to supply what differs (the look); the alignment term pulls the two
posterior means of one pose together (``contrastive`` also pushes the batch's other poses away).
Both need shared poses, which one-look data cannot give. The pose term (``pose_weight``) asks one
linear readout R, shared by every look and trained with the pass (not stored), to give the
pose's features π(p) (x and y standardised over D_T, cos and sin of the angle) from each look's
latent mean: unlike the alignment term its target is absolute, so pulling two looks together
cannot be met by one latent for every frame.

With ``family_partner: source`` the second look m' is always the source (look 0) and its latent
is the anchor (no alignment gradient through μ_0): the source's latent space, the one the pose
core's render r(p) and map live in, is what every look's encoder is pulled onto, and
G_m(z_0) - x_m(p) trains every look's decoder on source latents, as a target's head is used.
A source sample is then paired with the source: its cross-look terms compare two encodings of
one frame (with look vectors from two frames of the source).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import torch
from torch.nn import functional as F

from tem_continual.device import model_device
from tem_continual.errors import DatasetError, TemContinualError
from tem_continual.models.abstractor import kl_to_standard_normal, reconstruction_error
from tem_continual.models.base import to_float
from tem_continual.models.tem import TEM
from tem_continual.protocol import Phase1Config
from tem_continual.training.loop import History, LossFn, Terms, train

__all__ = [
    "Recolour",
    "centred_alignment",
    "contrastive_alignment",
    "cosine_alignment",
    "family_loss_fn",
    "family_parameters",
    "pair_means",
    "pose_features",
    "start_family",
    "train_family_alignment",
    "train_family_phase1",
]


def family_parameters(model: TEM) -> list[torch.nn.Parameter]:
    """What phase I over a family trains: the look conditioner and f_S, g_S."""
    if model.core.looks is None:
        raise TemContinualError("phase I over a family needs model.look_dim > 0")
    return [
        *model.core.looks.parameters(),
        *model.core.encoder.parameters(),
        *model.core.decoder.parameters(),
    ]


def decoding_parameters(model: TEM) -> list[torch.nn.Parameter]:
    """What the family pass trains after a kept alignment stage (``align_freeze``): g_S, the
    template's decoder and the FiLM map. The FiLM rows of the encoder's convolutions get no
    gradient (the encoding runs under no_grad), and Adam without weight decay leaves a
    parameter with a zero gradient exactly where it is."""
    looks = model.core.looks
    if looks is None:
        raise TemContinualError("phase I over a family needs model.look_dim > 0")
    return [
        *looks.template_decoder.parameters(),
        *looks.film.parameters(),
        *model.core.decoder.parameters(),
    ]


@torch.no_grad()
def start_family(model: TEM) -> None:
    """Start the family pass from the source's abstractor: the template head becomes Θ_X
    (and every look starts as the source, FiLM being zero), so the latent the source pass
    learnt is there from the first step. A VAE trained from scratch first sits where each
    head paints its look's mean image and z carries almost nothing, and a look-conditioned
    head makes that resting place better than a plain one; starting from a latent in use
    avoids depending on how soon it leaves (``family_start: scratch`` measures the other way,
    docs/results.md section 12)."""
    looks = model.core.looks
    if looks is None:
        raise TemContinualError("start_family: the core has no look conditioner")
    looks.template_encoder.load_state_dict(model.head.encoder.state_dict())
    looks.template_decoder.load_state_dict(model.head.decoder.state_dict())


def contrastive_alignment(mean: torch.Tensor, mean2: torch.Tensor) -> torch.Tensor:
    """InfoNCE over a batch of pose pairs: sample i of look m should be nearer (in squared
    distance, scaled by the latent size) to sample i of look m' than to any other pose of the
    batch, both ways. A plain ||μ_m - μ_m'||² pull has the trivial minimum of one latent for
    every frame (measured: weight 30 collapses z); the other poses push it apart."""
    d = mean.shape[1]
    logits = -torch.cdist(mean, mean2).pow(2) / d
    target = torch.arange(len(mean), device=mean.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


COSINE_TEMPERATURE = 0.1


def cosine_alignment(mean: torch.Tensor, mean2: torch.Tensor) -> torch.Tensor:
    """InfoNCE on cosine similarities at temperature 0.1 (SimCLR's form). The squared-distance
    form above divides by the latent size, so with latent means of spread ~0.1 its logits span
    a few hundredths and its softmax is near uniform; the cosine's span [-10, 10] whatever the
    latent's scale, so neither the KL's pull towards 0 nor a collapse can meet it."""
    a, b = F.normalize(mean, dim=1), F.normalize(mean2, dim=1)
    logits = a @ b.T / COSINE_TEMPERATURE
    target = torch.arange(len(mean), device=mean.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def centred_alignment(mean: torch.Tensor, mean2: torch.Tensor) -> torch.Tensor:
    """The cosine InfoNCE on latent means less the batch's mean latent (both looks' together).
    A latent whose frames share a large common part (measured on the default 16-look core:
    its batch mean's norm is 0.98 against 1.54 per frame) puts every pair at a similar cosine
    (0.49 for a pose pair, 0.44 for any two frames), so the softmax starts near uniform and
    sits there for thousands of steps; less that common part, 0.14 against 0.003 (centring as
    a projection head's batch norm does in SimCLR). Measured, it does not align: what is left
    is mostly the look, and the term stays above a uniform guess (docs/results.md section 12)."""
    centre = torch.cat([mean, mean2]).mean(dim=0, keepdim=True)
    return cosine_alignment(mean - centre, mean2 - centre)


#: the alignment terms that push other poses apart, by ``align`` (``mse`` is a plain pull)
INFONCE = {
    "contrastive": contrastive_alignment,
    "cosine": cosine_alignment,
    "centred": centred_alignment,
}


def pose_features(poses: torch.Tensor) -> torch.Tensor:
    """π(p) of poses (N, 3) = (x, y, angle in degrees): x and y standardised over these poses,
    then cos and sin of the angle, (N, 4) float32."""
    poses = torch.as_tensor(poses, dtype=torch.float64)
    xy = poses[:, :2]
    xy = (xy - xy.mean(dim=0)) / xy.std(dim=0).clamp_min(1e-6)
    angle = torch.deg2rad(poses[:, 2:3])
    return torch.cat([xy, angle.cos(), angle.sin()], dim=1).float()


def family_loss_fn(
    model: TEM,
    looks: torch.Tensor,
    cfg: Phase1Config,
    readout: torch.nn.Linear | None = None,
    poses: torch.Tensor | None = None,
) -> LossFn:
    """The minibatch loss over pose-paired frames ``looks`` (M, N, S, S, 3) uint8; sample
    index i is pose ``i % N`` in look ``i // N``, its partner look and code frames drawn.
    ``readout`` and the pose features ``poses`` (N, 4) make the pose term."""
    conditioner = model.core.looks
    assert conditioner is not None
    m_looks, n = looks.shape[:2]
    device = model_device(model)
    flat = looks.flatten(0, 1)
    if (readout is None) != (poses is None):
        raise TemContinualError("family_loss_fn: the pose term needs both readout and poses")
    targets = poses.to(device) if poses is not None else None
    anchored = cfg.family_partner == "source"

    def frames(look: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        return to_float(flat[look * n + pose].to(device))

    frozen = cfg.align_freeze  # the encoding side is the alignment stage's, kept as it is

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        b = idx.shape[0]
        pose, look = idx % n, idx // n
        # the partner: another look when there is one (a family of one is plain phase I);
        # with family_partner "source", the source (look 0), the anchor of the pair
        shift = torch.randint(1, max(2, m_looks), (b,)) if m_looks > 1 else torch.zeros_like(look)
        other = (look + shift) % m_looks if not anchored else torch.zeros_like(look)
        x, x2 = frames(look, pose), frames(other, pose)
        with torch.no_grad() if frozen else contextlib.nullcontext():
            s = conditioner.look(frames(look, torch.randint(0, n, (b,))))
            s2 = conditioner.look(frames(other, torch.randint(0, n, (b,))))
            mean, logvar = model.core.encoder(conditioner.encode(x, s))
            mean2, logvar2 = model.core.encoder(conditioner.encode(x2, s2))
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
        z2 = mean2 + torch.randn_like(mean2) * (0.5 * logvar2).exp()
        h, h2 = model.core.decoder(z), model.core.decoder(z2)
        rec = reconstruction_error(conditioner.decode(h, s), x)
        rec2 = reconstruction_error(conditioner.decode(h2, s2), x2)
        kl = kl_to_standard_normal(mean, logvar).clamp(min=cfg.free_nats)
        kl2 = kl_to_standard_normal(mean2, logvar2).clamp(min=cfg.free_nats)
        vae = 0.5 * (rec + rec2 + cfg.kl_weight * (kl + kl2))
        loss = vae.mean()
        terms: Terms = {}
        if m_looks > 1 and cfg.translate_weight > 0:
            cross = reconstruction_error(conditioner.decode(h, s2), x2)
            cross2 = reconstruction_error(conditioner.decode(h2, s), x)
            translate = 0.5 * (cross + cross2).mean()
            loss = loss + cfg.translate_weight * translate
            terms["translate_mse"] = translate.detach() / x[0].numel()
        if m_looks > 1 and cfg.align_weight > 0 and not frozen:
            anchor = mean2.detach() if anchored else mean2
            if cfg.align in INFONCE:
                align = INFONCE[cfg.align](mean, anchor)
            else:
                align = (mean - anchor).pow(2).sum(dim=1).mean()
            loss = loss + cfg.align_weight * align
            terms["align"] = align.detach()
        if readout is not None and targets is not None:
            want = targets[pose.to(device)]
            err, err2 = (readout(mean) - want).pow(2).sum(1), (readout(mean2) - want).pow(2).sum(1)
            pose_err = 0.5 * (err + err2).mean()
            loss = loss + cfg.pose_weight * pose_err
            terms["pose"] = pose_err.detach()
        pixels = x[0].numel()
        terms["recon_mse"] = 0.5 * (rec + rec2).detach().mean() / pixels
        terms["kl"] = 0.5 * (kl + kl2).detach().mean()
        return loss, terms

    return loss_fn


#: a transform of a batch of float frames (B, 3, S, S) (pair_means's recolouring)
Recolour = Callable[[torch.Tensor], torch.Tensor]


def pair_means(
    model: TEM,
    looks: torch.Tensor,
    look: torch.Tensor,
    other: torch.Tensor,
    pose: torch.Tensor,
    code_poses: int,
    recolour: Callable[[int], Recolour] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior means of pose ``pose`` in looks ``look`` and ``other`` of pose-paired frames
    (M, N, S, S, 3), each head made from the look vector of a frame drawn among the first
    ``code_poses`` of its look, as the family pass makes them. ``recolour(b)``, when given, is
    called once per side and gives the transform of that side's float frames (B, 3, S, S),
    the pose's and the head's alike, so each side stays one look (align_probe.py --jitter)."""
    conditioner = model.core.looks
    if conditioner is None:
        raise TemContinualError("pose pairs need a look-conditioned core (model.look_dim > 0)")
    device = model_device(model)
    b = pose.shape[0]

    def side(which: torch.Tensor) -> torch.Tensor:
        view = recolour(b) if recolour is not None else (lambda frames: frames)

        def frames(at: torch.Tensor) -> torch.Tensor:
            return view(to_float(looks[which, at].to(device)))

        s = conditioner.look(frames(torch.randint(0, code_poses, (b,))))
        return model.core.encoder(conditioner.encode(frames(pose), s))[0]

    return side(look), side(other)


def train_family_alignment(
    model: TEM,
    looks: torch.Tensor,
    cfg: Phase1Config,
    *,
    seed: int = 0,
    progress: bool = True,
    desc: str = "phase I (alignment stage over the family)",
) -> History:
    """``cfg.align_epochs`` passes of the alignment term alone (``align`` contrastive or
    cosine) over the family's pose pairs, at the constant ``cfg.align_lr``: the look
    conditioner and f_S learn a code of the pose that the looks share before the family pass
    asks them to reconstruct. Alone the term stays near a uniform guess for about a thousand
    steps before it falls (docs/results.md section 12, benchmarks/align_probe.py), longer than
    a family pass of the quick protocols lasts."""
    if cfg.align not in INFONCE:
        raise TemContinualError("the alignment stage needs align contrastive or cosine")
    conditioner = model.core.looks
    if conditioner is None:
        raise TemContinualError("the alignment stage needs model.look_dim > 0")
    m_looks, n = looks.shape[:2]
    if m_looks < 2:
        raise DatasetError("the alignment stage needs a family of at least two looks")
    term = INFONCE[cfg.align]

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        pose, look = idx % n, idx // n
        other = (look + torch.randint(1, m_looks, (idx.shape[0],))) % m_looks
        align = term(*pair_means(model, looks, look, other, pose, n))
        return align, {"align": align.detach()}

    model.train()
    return train(
        loss_fn,
        [*conditioner.parameters(), *model.core.encoder.parameters()],
        m_looks * n,
        epochs=cfg.align_epochs,
        batch_size=cfg.batch_size,
        lr=cfg.align_lr,
        schedule="constant",
        seed=seed,
        model=model,
        desc=desc,
        progress=progress,
    )


def train_family_phase1(
    model: TEM,
    looks: torch.Tensor,
    cfg: Phase1Config,
    *,
    seed: int = 0,
    progress: bool = True,
    desc: str = "phase I (abstractor over the family)",
    poses: torch.Tensor | None = None,
) -> History:
    """Phase I of a family core on pose-paired frames (M, N, S, S, 3) uint8; an epoch is one
    pass over every (look, pose). ``model.head`` is left as it is (the caller makes the
    source's head from the trained conditioner). ``poses`` (N, 3), the poses of the N
    frames, are needed when ``cfg.pose_weight`` > 0."""
    if looks.ndim != 5 or looks.shape[0] < 1 or looks.shape[1] < 1:
        raise DatasetError(
            f"phase I over a family: expected frames (M, N, S, S, 3), got {tuple(looks.shape)}"
        )
    readout, features = None, None
    if cfg.pose_weight > 0:
        if poses is None or tuple(poses.shape) != (looks.shape[1], 3):
            got = None if poses is None else tuple(poses.shape)
            raise DatasetError(
                f"phase I over a family: pose_weight > 0 needs the frames' poses "
                f"({looks.shape[1]}, 3), got {got}"
            )
        features = pose_features(poses)
        # zero-initialised: deterministic, and its first gradients reach R before the latent
        readout = torch.nn.Linear(model.arch.model.latent_dim, features.shape[1])
        torch.nn.init.zeros_(readout.weight)
        torch.nn.init.zeros_(readout.bias)
        readout.to(model_device(model))
    params = decoding_parameters(model) if cfg.align_freeze else family_parameters(model)
    model.train()
    return train(
        family_loss_fn(model, looks, cfg, readout, features),
        [*params, *(readout.parameters() if readout is not None else ())],
        looks.shape[0] * looks.shape[1],
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        schedule=cfg.schedule,
        seed=seed,
        model=model,
        desc=desc,
        progress=progress,
    )
