"""Zero-interaction adaptation (paper section III-A, Algorithm 1, eq. 8-11).

The source model f_X f_S p_ω g_S g_X is extended to a paired-stream abstractor: a target
stream f_Y f_S g_S g_Y shares the core's f_S and g_S. With

    F_X = f_S ∘ f_X,  G_X = g_X ∘ g_S,  F_Y = f_S ∘ f_Y,  G_Y = g_Y ∘ g_S,
    T_YX = G_X ∘ F_Y  (target -> source style),  T_XY = G_Y ∘ F_X  (source -> target style),

the paper's transfer loss is (eq. 11, weights as printed)

    L_transfer = L_cycle + λ_Y L^X_recons + λ_X L^Y_recons,
    L_cycle    = 1/|D^Y_O| Σ_y ||T_XY(T_YX(y)) - y||²                       (eq. 8)
    L^Y_recons = L_abs on D^Y_O through the target stream                   (eq. 9)
    L^X_recons = L_abs on a batch of D^X_O through the source stream        (eq. 10)

Only Θ_Y = (f_Y, g_Y) trains: the core (f_S, g_S, p_ω) and every stored head stay frozen, so
nothing already learned can change. With Θ_X frozen too, L^X_recons has no trainable input; it
is computed and logged (it shows the source mapping is intact) but carries no gradient. Data:
the target's one initial observation o_0 (more observations optional), never a transition,
while iterating over batches of the source's D^X_O as Algorithm 1 does. ``source_cycle`` (off
in the paper) adds CycleGAN's other direction ||T_YX(T_XY(x)) - x||² over those source batches.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tem_continual.errors import TemContinualError
from tem_continual.models.abstractor import kl_to_standard_normal, reconstruction_error
from tem_continual.models.base import to_float
from tem_continual.models.tem import TEM, Head
from tem_continual.protocol import AdaptConfig
from tem_continual.training.adversarial import adversarial_head, adversarial_loss_fn
from tem_continual.training.heads import ColourMappedHead, init_head
from tem_continual.training.loop import History, Terms, train
from tem_continual.training.phases import abstractor_loss
from tem_continual.training.windows import as_tensor


@dataclass
class Adaptation:
    """What adaptation produced: the new head Θ_Y and how it was trained."""

    head: Head
    history: History
    method: str
    target_observations: int
    transitions: int


def cycle_loss(model: TEM, head_y: Head, y: torch.Tensor) -> torch.Tensor:
    """L_cycle (eq. 8): mean over y of ||T_XY(T_YX(y)) - y||², summed over pixels.

    T_YX(y) = G_X(F_Y(y)) renders y in the source's style; T_XY maps it back through the target
    stream. The translations use posterior means (deterministic maps).
    """
    t_yx = model.decode(model.encode(y, head_y))
    back = model.decode(model.encode(t_yx), head_y)
    return reconstruction_error(back, y).mean()


def source_cycle_loss(model: TEM, head_y: Head, x: torch.Tensor) -> torch.Tensor:
    """The X -> Y -> X direction: mean ||T_YX(T_XY(x)) - x||² (beyond the paper)."""
    t_xy = model.decode(model.encode(x), head_y)
    back = model.decode(model.encode(t_xy, head_y))
    return reconstruction_error(back, x).mean()


def _transfer_loss_fn(
    model: TEM,
    head_y: nn.Module,
    x_frames: torch.Tensor,
    y: torch.Tensor,
    cfg: AdaptConfig,
    kl_weight: float,
    free_nats: float,
) -> Any:
    """Eq. 11's L_transfer on a batch of source indices (plus the optional source cycle)."""

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        x = to_float(x_frames[idx])
        l_cycle = cycle_loss(model, head_y, y)
        mean, logvar = model.posterior(y, head_y)
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
        l_y, _ = abstractor_loss(y, model.decode(z, head_y), mean, logvar, kl_weight, free_nats)
        with torch.no_grad():
            mx, lvx = model.posterior(x)
            l_x, _ = abstractor_loss(x, model.decode(mx), mx, lvx, kl_weight, free_nats)
        loss = l_cycle + cfg.lambda_y * l_x + cfg.lambda_x * l_y
        terms = {
            "cycle": l_cycle.detach(),
            "recons_y": l_y.detach(),
            "recons_x": l_x,
        }
        if cfg.source_cycle > 0:
            l_sc = source_cycle_loss(model, head_y, x)
            loss = loss + cfg.source_cycle * l_sc
            terms["source_cycle"] = l_sc.detach()
        return loss, terms

    return loss_fn


def _frames(observations: Any, model: TEM, what: str) -> torch.Tensor:
    """Observations as the model takes them, (n, S, S, 3) uint8 with S its frame size (one
    frame may come without the batch axis), or a TemContinualError naming what is wrong: a
    float frame in [0, 1] would be divided by 255 again and train a head on a black image."""
    if observations is None:
        raise TemContinualError(f"adapt: needs {what}, got none")
    try:
        frames = as_tensor(observations)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TemContinualError(
            f"adapt: {what} must be an array of uint8 frames, got {type(observations).__name__} "
            f"({exc})"
        ) from None
    if frames.numel() == 0:
        raise TemContinualError(f"adapt: needs at least one {what[:-1]}")
    if frames.dim() == 3:
        frames = frames.unsqueeze(0)
    s = model.frame_size
    if frames.dtype != torch.uint8:
        raise TemContinualError(f"adapt: {what} must be uint8 frames, got {frames.dtype}")
    if frames.dim() != 4 or tuple(frames.shape[1:]) != (s, s, 3):
        raise TemContinualError(
            f"adapt: {what} must be (n, {s}, {s}, 3) frames for this model, got "
            f"{tuple(frames.shape)}"
        )
    if len(frames) == 0:
        raise TemContinualError(f"adapt: needs at least one {what[:-1]}")
    return frames


def _target_frames(target_observations: Any, model: TEM) -> torch.Tensor:
    return _frames(target_observations, model, "target observations")


def _fit(
    loss_fn: Any,
    params: list[nn.Parameter],
    n: int,
    model: TEM,
    head: nn.Module,
    cfg: AdaptConfig,
    seed: int,
    progress: bool,
    desc: str,
) -> History:
    both = nn.ModuleDict({"model": model, "head_y": head})
    return train(
        loss_fn,
        params,
        n,
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        schedule="onecycle",
        seed=seed,
        model=both,
        desc=desc,
        progress=progress,
    )


def adapt_paper(
    model: TEM,
    source_observations: Any,
    target_observations: Any,
    cfg: AdaptConfig,
    *,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "adapt (Algorithm 1)",
    target_transitions: Any = None,
) -> Adaptation:
    """Algorithm 1: train a new head Θ_Y from target observations only (no transitions).

    ``model`` is the source TEM (core + Θ_X); it is not modified. ``source_observations`` is
    D^X_O (M, S, S, 3) uint8, ``target_observations`` D^Y_O (n, S, S, 3) uint8, n = 1 in the
    paper. Returns the new head and the training history.
    """
    x_frames = _frames(source_observations, model, "source observations")
    y_frames = _target_frames(target_observations, model)
    y = to_float(y_frames)
    head_y = init_head(model, cfg.init, seed, y_frames)
    head_y.train()
    loss_fn = _transfer_loss_fn(model, head_y, x_frames, y, cfg, kl_weight, free_nats)
    history = _fit(
        loss_fn, list(head_y.parameters()), len(x_frames), model, head_y, cfg, seed, progress, desc
    )
    head_y.eval()
    return Adaptation(head_y, history, "paper", len(y_frames), 0)


def adapt_colour(
    model: TEM,
    source_observations: Any,
    target_observations: Any,
    cfg: AdaptConfig,
    *,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "adapt (colour maps)",
    target_transitions: Any = None,
) -> Adaptation:
    """Zero-interaction adaptation of a colour-mapped head (``training/heads.py``).

    Θ_Y = Θ_X with a 3x3 input colour map and a 3x3 + bias output colour map, trained with the
    paper's L_transfer (eq. 11) from the target observations alone; then folded into a plain
    head. The restriction keeps one image from re-drawing the head (the paper's full head
    over-fits or collapses there; see docs/results.md).
    """
    x_frames = _frames(source_observations, model, "source observations")
    y_frames = _target_frames(target_observations, model)
    y = to_float(y_frames)
    mapped = ColourMappedHead(init_head(model, "clone", seed, y_frames))
    loss_fn = _transfer_loss_fn(model, mapped, x_frames, y, cfg, kl_weight, free_nats)
    history = _fit(
        loss_fn, mapped.trainable(), len(x_frames), model, mapped, cfg, seed, progress, desc
    )
    head = mapped.materialize()
    head.eval()
    return Adaptation(head, history, "colour", len(y_frames), 0)


def dynamics_loss(
    model: TEM,
    head_y: nn.Module,
    o: torch.Tensor,
    a: torch.Tensor,
    o_next: torch.Tensor,
    kl_weight: float,
    free_nats: float,
    latent_weight: float,
) -> tuple[torch.Tensor, Terms]:
    """A head taught through the frozen predictor by target transitions (o, a, o').

    L = L_abs(o) + L_abs(o') through the target stream (eq. 9 on both frames)
        + ||G_Y(p_ω(F_Y(o), a)) - o'||²       (the frozen predictor's pixel error, as eq. 6)
        + w ||p_ω(F_Y(o), a) - F_Y(o')||²     (latent consistency, as eq. 5)
    """
    both = torch.cat([o, o_next])
    mean, logvar = model.posterior(both, head_y)
    z = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
    l_rec, _ = abstractor_loss(both, model.decode(z, head_y), mean, logvar, kl_weight, free_nats)
    z_o, z_next = mean[: len(o)], mean[len(o) :]
    with torch.no_grad():  # a keyed pose core localises o by its key (no gradient either way)
        keys = model.localiser_keys(o)
    z_hat = model.step_latent(z_o, a, keys)
    l_raw = reconstruction_error(model.decode(z_hat, head_y), o_next).mean()
    l_lat = (z_hat - z_next).pow(2).sum(dim=1).mean()
    loss = 2 * l_rec + l_raw + latent_weight * l_lat
    return loss, {
        "recons": l_rec.detach(),
        "raw": l_raw.detach(),
        "latent": l_lat.detach(),
    }


def adapt_dynamics(
    model: TEM,
    source_observations: Any,
    target_observations: Any,
    cfg: AdaptConfig,
    *,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "adapt (dynamics)",
    target_transitions: Any = None,
) -> Adaptation:
    """A new head from ``cfg.transitions`` target transitions (core and Θ_X frozen; clone init).

    Each epoch makes as many steps as the paper's method would over D^X_O, drawing target
    transitions cyclically, so a small budget is not a small amount of optimisation.
    """
    if target_transitions is None:
        raise TemContinualError("adapt.method 'dynamics' needs target transitions")
    obs_all = _frames(target_transitions.obs, model, "target transitions' observations")
    nxt_all = _frames(target_transitions.next_obs, model, "target transitions' next observations")
    act_all = as_tensor(target_transitions.actions)
    if not len(obs_all) == len(nxt_all) == len(act_all):
        raise TemContinualError(
            f"adapt: target transitions disagree in length: {len(obs_all)} observations, "
            f"{len(act_all)} actions, {len(nxt_all)} next observations"
        )
    if cfg.transitions < 1:
        raise TemContinualError("adapt.transitions: 'dynamics' needs at least one transition")
    if len(act_all) < cfg.transitions:  # the summary and the sweep rows record cfg.transitions
        raise TemContinualError(
            f"adapt.transitions: asked for {cfg.transitions}, the target's D_T holds {len(act_all)}"
        )
    if act_all.dtype.is_floating_point or act_all.dim() != 1:
        raise TemContinualError(
            f"adapt: target actions must be a 1-d integer array, got {act_all.dtype} "
            f"{tuple(act_all.shape)}"
        )
    if int(act_all.min()) < 0 or int(act_all.max()) >= model.n_actions:
        raise TemContinualError(
            f"adapt: target actions must be in [0, {model.n_actions}), got "
            f"{int(act_all.min())}..{int(act_all.max())}"
        )
    obs, act, nxt = (t[: cfg.transitions] for t in (obs_all, act_all, nxt_all))
    n = len(act)
    start = obs[: cfg.target_observations]  # a look-conditioned core's look, as other methods
    head_y: nn.Module
    if cfg.head == "colour":
        head_y = ColourMappedHead(init_head(model, "clone", seed, start))
        params = head_y.trainable()
    else:
        head_y = init_head(model, cfg.init, seed, start)
        head_y.train()
        params = list(head_y.parameters())

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        i = idx % n
        return dynamics_loss(
            model,
            head_y,
            to_float(obs[i]),
            act[i],
            to_float(nxt[i]),
            kl_weight,
            free_nats,
            cfg.latent_weight,
        )

    steps_per_epoch = max(n, len(as_tensor(source_observations)))
    history = _fit(loss_fn, params, steps_per_epoch, model, head_y, cfg, seed, progress, desc)
    head = head_y.materialize() if isinstance(head_y, ColourMappedHead) else head_y
    head.eval()
    return Adaptation(head, history, "dynamics", 0, n)


def adapt_adversarial(
    model: TEM,
    source_observations: Any,
    target_observations: Any,
    cfg: AdaptConfig,
    *,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "adapt (adversarial)",
    target_transitions: Any = None,
) -> Adaptation:
    """Eq. 11 plus CycleGAN's image discriminators (``training/adversarial.py``), from the
    target observations alone; ``adapt.head`` picks a whole head or colour maps around Θ_X."""
    x_frames = _frames(source_observations, model, "source observations")
    y_frames = _target_frames(target_observations, model)
    y = to_float(y_frames)
    head_y = adversarial_head(model, cfg, seed, y_frames)
    colour = isinstance(head_y, ColourMappedHead)
    params = head_y.trainable() if colour else list(head_y.parameters())
    transfer = _transfer_loss_fn(model, head_y, x_frames, y, cfg, kl_weight, free_nats)
    loss_fn = adversarial_loss_fn(model, head_y, x_frames, y, cfg, transfer, seed)
    history = _fit(loss_fn, params, len(x_frames), model, head_y, cfg, seed, progress, desc)
    head = head_y.materialize() if colour else head_y
    head.eval()
    return Adaptation(head, history, "adversarial", len(y_frames), 0)


def adapt_zero_shot(
    model: TEM,
    source_observations: Any,
    target_observations: Any,
    cfg: AdaptConfig,
    *,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "adapt (zero-shot)",
    target_transitions: Any = None,
) -> Adaptation:
    """No training: the head a family core makes from the target observations' look vector
    (models/looks.py). Needs a core trained with ``model.look_dim > 0``."""
    y_frames = _target_frames(target_observations, model)
    head = model.look_head(to_float(y_frames))
    head.eval()
    return Adaptation(head, History(desc), "zero-shot", len(y_frames), 0)


def adapt_look_fit(
    model: TEM,
    source_observations: Any,
    target_observations: Any,
    cfg: AdaptConfig,
    *,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "adapt (look fit)",
    target_transitions: Any = None,
) -> Adaptation:
    """The zero-shot head with its look vector fitted to the target observations: s starts at
    their mean E(y) and ``look_steps`` Adam steps minimise eq. 9 (L_abs of y through the head
    of s); only the L numbers of s train, the core and the look conditioner stay frozen.

    Why: E is an amortised guess learnt from the family's M looks, and a new look's guess can
    be off where a search over s is not; yet every s gives a head the family's FiLM maps can
    make, so one image cannot re-draw the head as a free one would (``paper`` over-fits)."""
    looks = model.core.looks
    if looks is None:
        raise TemContinualError(
            "adapt.method: look-fit needs a look-conditioned core (model.look_dim > 0)"
        )
    y_frames = _target_frames(target_observations, model)
    y = to_float(y_frames)
    with torch.no_grad():
        s = nn.Parameter(looks.look(y).mean(dim=0).clone())
    n = len(y)

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        batch = y[idx % n]
        code = s.expand(len(batch), -1)
        mean, logvar = model.core.encoder(looks.encode(batch, code))
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
        rec = reconstruction_error(looks.decode(model.core.decoder(z), code), batch)
        kl = kl_to_standard_normal(mean, logvar).clamp(min=free_nats)
        loss = (rec + kl_weight * kl).mean()
        return loss, {"recon_mse": rec.detach().mean() / batch[0].numel()}

    # one pass of look_steps samples (each the target observations again), one step each
    history = train(
        loss_fn,
        [s],
        cfg.look_steps,
        epochs=1,
        batch_size=1,
        lr=cfg.lr,
        schedule="onecycle",
        seed=seed,
        model=model,
        desc=desc,
        progress=progress,
    )
    head = looks.head_for(s.detach(), Head(model.arch).to(y.device))
    head.eval()
    return Adaptation(head, history, "look-fit", len(y_frames), 0)


def adapt_decoder_fit(
    model: TEM,
    source_observations: Any,
    target_observations: Any,
    cfg: AdaptConfig,
    *,
    kl_weight: float = 1.0,
    free_nats: float = 0.0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "adapt (decoder fit)",
    target_transitions: Any = None,
) -> Adaptation:
    """The zero-shot head with the biases of its decoder's two convolutions (a per-channel
    shift, the form the family's FiLM maps set) fitted to the target observations by
    ``look_steps`` Adam steps on their reconstruction through the posterior mean. The encoder,
    every weight and the core stay, so the latent of every frame is the zero-shot head's.

    Why: on a core whose encoding was kept after an alignment stage (``align_freeze``) a new
    look's latent is aligned, but its zero-shot decoder renders it worse than the look's mean
    image (docs/results.md section 12). head_channels + 3 numbers (19 at the quick widths)
    fitted to the one image correct its colours; the whole decoder fitted to it learns that
    one frame instead (measured in the same section)."""
    if model.core.looks is None:
        raise TemContinualError(
            "adapt.method: decoder-fit needs a look-conditioned core (model.look_dim > 0)"
        )
    y = to_float(_target_frames(target_observations, model))
    head = model.look_head(y)
    with torch.no_grad():
        z = model.encode(y, head)
    shifts = [head.decoder.net[0].bias, head.decoder.net[2].bias]
    n = len(y)

    def loss_fn(idx: torch.Tensor) -> tuple[torch.Tensor, Terms]:
        batch = y[idx % n]
        rec = reconstruction_error(model.decode(z[idx % n], head), batch)
        return rec.mean(), {"recon_mse": rec.detach().mean() / batch[0].numel()}

    history = train(
        loss_fn,
        shifts,
        cfg.look_steps,
        epochs=1,
        batch_size=1,
        lr=cfg.lr,
        schedule="onecycle",
        seed=seed,
        model=model.with_head(head),
        desc=desc,
        progress=progress,
    )
    head.eval()
    return Adaptation(head, history, "decoder-fit", n, 0)


METHODS = {
    "paper": adapt_paper,
    "colour": adapt_colour,
    "adversarial": adapt_adversarial,
    "dynamics": adapt_dynamics,
    "zero-shot": adapt_zero_shot,
    "look-fit": adapt_look_fit,
    "decoder-fit": adapt_decoder_fit,
}


# What `adapt.method: auto` runs is read from measured rows: `python benchmarks/adaptation.py
# PROTOCOL --auto-table tem_continual/training/auto_methods.json` writes them (with the protocol
# and the commit they came from); docs/results.md section 7 shows the sweep behind them. The
# shipped rows were measured on the quick Markov core (the file's "quick" at its commit, now
# protocols/quick-markov.yaml); the pose core's quick.yaml reads the same table.
AUTO_TABLE = Path(__file__).with_name("auto_methods.json")


def auto_choices(path: Path = AUTO_TABLE) -> dict[int, tuple[str, str]]:
    """budget -> (method, head): at each measured budget, the method whose mean over the
    measured targets of TEM's mean K-step error / oh_full's is lowest."""
    try:
        rows = json.loads(path.read_text())["rows"]
        ratios: dict[int, dict[str, list[float]]] = {}
        for r in rows:
            ratios.setdefault(int(r["budget"]), {}).setdefault(str(r["method"]), []).append(
                float(r["to_oh_full"])
            )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise TemContinualError(f"{path}: unreadable auto-method table ({exc})") from None
    choices = {}
    for budget, methods in ratios.items():
        best = min(methods, key=lambda m: sum(methods[m]) / len(methods[m]))
        method, _, head = best.partition(":")
        choices[budget] = (method, head or "full")
    if 0 not in choices or not any(b > 0 for b in choices):
        raise TemContinualError(f"{path}: needs rows at budget 0 and at some budget above 0")
    return choices


def resolve(cfg: AdaptConfig, table: Path = AUTO_TABLE) -> AdaptConfig:
    """``cfg`` with ``method: auto`` replaced by the best measured method (and head): at budget 0
    the best zero-interaction method, else the one that won at the measured budget nearest to
    ``adapt.transitions`` on a log scale. Any other method is returned as given."""
    if cfg.method != "auto":
        return cfg
    choices = auto_choices(table)
    budget = 0
    if cfg.transitions:
        measured = [b for b in choices if b > 0]
        budget = min(measured, key=lambda b: abs(math.log1p(b) - math.log1p(cfg.transitions)))
    method, head = choices[budget]
    return dataclasses.replace(cfg, method=method, head=head)


def adapt(
    model: TEM,
    source_observations: Any,
    target_observations: Any,
    cfg: AdaptConfig,
    **kwargs: Any,
) -> Adaptation:
    """Run the adaptation method the protocol names (``adapt.method``; ``auto`` resolved)."""
    cfg = resolve(cfg)
    try:
        method = METHODS[cfg.method]
    except KeyError:
        raise TemContinualError(
            f"adapt.method: unknown method {cfg.method!r} (known: {', '.join(METHODS)})"
        ) from None
    return method(model, source_observations, target_observations, cfg, **kwargs)
