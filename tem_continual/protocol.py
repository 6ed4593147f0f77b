"""The protocol YAML: one file declares a whole run (environments, data, models, adaptation).

``load_protocol(path)`` returns a frozen, validated :class:`Protocol`. Every error names the
file, the key path and (an excerpt of) the bad value; unknown keys are errors. The YAML reader
refuses duplicate keys, nesting deeper than ``MAX_DEPTH`` and aliases that expand beyond
``MAX_NODES`` values, so a small file cannot cost more than it says; sizes have sanity limits
(``TEM_CONTINUAL_NO_LIMITS=1`` lifts them) and shapes are checked against the frame size, all
before anything is created. ``docs/protocols.md`` lists every key with its default; keep the
two in step.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import yaml

from tem_continual.errors import InvalidNameError, ProtocolError
from tem_continual.names import check_name
from tem_continual.typed import NO_LIMITS_VAR, JsonObject, excerpt, field, from_mapping, to_mapping

#: A protocol file larger than this is refused unread (real ones are a few kilobytes).
MAX_FILE_BYTES = 1_000_000
#: Deepest nesting of YAML collections accepted (real protocols nest 4 levels).
MAX_DEPTH = 32
#: Values (scalars and collections) the document may expand to, aliases counted each time.
MAX_NODES = 100_000
#: Estimated parameters of TEM or the baseline above which a protocol is refused (sanity limit).
MAX_PARAMETERS = 1_000_000_000


@dataclass(frozen=True)
class Appearance:
    """How one variant looks: a texture map (wall texture or flat -> another) and a light level."""

    textures: dict[str, str] = field(
        {}, help="wall texture or flat name -> the name drawn instead (names from freedoom2.wad)"
    )
    light: int | None = field(
        None, min=0, max=255, help="lightlevel of every sector; null keeps the map's own"
    )


@dataclass(frozen=True)
class FamilyConfig:
    """A family of random looks the core is trained over (domain randomisation): look 0 is the
    source's own appearance, looks 1..M-1 are drawn (envs/looks.py)."""

    looks: int = field(
        4, min=1, limit=4096, help="M, the looks of the family, the source's own included"
    )
    seed: int = field(0, min=0, max=2**31 - 1, help="decides the drawn looks")
    light: list[int] = field(
        [120, 255],
        min_items=2,
        max_items=2,
        item_min=0,
        item_limit=255,
        help="[low, high]: each drawn look's light level is drawn from this range",
    )
    transitions: int | None = field(
        None,
        min=1,
        limit=10_000_000,
        help="transitions per drawn look: the source D_T's first episodes replayed in it "
        "(pose-paired); null: all of D_T",
    )

    def __post_init__(self) -> None:
        lo, hi = self.light
        if lo > hi:
            raise ProtocolError(f"light: low {lo} is above high {hi}")


@dataclass(frozen=True)
class SequenceEntry:
    name: str = field(help="store key of the environment: ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    appearance: Appearance = field(Appearance(), help="how it looks; empty = the scenario as is")
    family: FamilyConfig | None = field(
        None,
        help="source only: train the core over a family of random looks of the scenario "
        "(null: the source's look alone, the paper's)",
    )

    def __post_init__(self) -> None:
        try:
            check_name(self.name)
        except InvalidNameError as exc:
            raise ProtocolError(f"name: {exc}") from None


@dataclass(frozen=True)
class ExploreConfig:
    """The exploring policy: persistent random actions from the scenario's random spawn spots."""

    persistence: int = field(4, min=1, max=100, help="mean number of steps an action is repeated")
    forward_bias: float = field(0.5, min=0.0, max=1.0, help="probability a new action is forward")
    episode_steps: int = field(200, min=1, limit=100_000, help="steps before a fresh spawn")


@dataclass(frozen=True)
class DataConfig:
    transitions: int = field(5000, min=1, limit=10_000_000, help="|D_T| per environment")
    source_transitions: int | None = field(
        None,
        min=1,
        limit=10_000_000,
        help="|D_T| of the source alone, the data the core (and the source's Oh model) trains "
        "on; null: data.transitions. The targets keep data.transitions",
    )
    observations: int | None = field(
        None, min=1, limit=10_000_000, help="|D_O|; default: every o_t of D_T"
    )
    test_trajectories: int = field(
        10, min=1, limit=10_000, help="N_t test trajectories per environment"
    )
    horizon: int = field(50, min=1, limit=1000, help="K on the source")
    target_horizon: int = field(30, min=1, limit=1000, help="K on the targets")
    frame_size: int = field(64, min=16, max=256, help="observations are S x S x 3 uint8")
    frame_skip: int = field(6, min=1, max=64, help="tics a move key is held per step")
    turn_degrees: float = field(30.0, min=1.0, max=180.0, help="one turn action, exact")
    explore: ExploreConfig = field(ExploreConfig(), help="the exploring policy")


Schedule = Literal["onecycle", "constant"]
Device = Literal["auto", "cpu", "cuda"]


@dataclass(frozen=True)
class ModelConfig:
    """TEM's sizes: the head (individual encoder/decoder) and the core (shared parts, predictor)."""

    latent_dim: int = field(64, min=1, limit=4096, help="d, the size of z")
    head_channels: int = field(32, min=1, limit=1024, help="width of f_X and g_X")
    core_channels: list[int] = field(
        [64, 128, 256],
        min_items=1,
        max_items=7,
        item_min=1,
        item_limit=4096,
        help="widths of f_S's stride-2 convs (g_S mirrors them)",
    )
    predictor_hidden: int = field(512, min=1, limit=65_536, help="width of the predictor's MLP")
    predictor_factors: int = field(512, min=1, limit=65_536, help="factors of (W_z z) * (W_a a)")
    dynamics: Literal["markov", "recurrent", "pose"] = field(
        "markov",
        help="the core's predictor: markov (the paper's p_ω, one latent in), recurrent "
        "(a GRU state h_t updated from z_t and a_t; part of the core) or pose (the state is "
        "the agent's pose, learnt on the source with the pose ViZDoom records as supervision: "
        "localised from the context, moved along the actions, rendered to z)",
    )
    state_dim: int = field(256, min=1, limit=65_536, help="recurrent: size of the GRU state h_t")
    pose_frequencies: int = field(
        6, min=1, limit=16, help="pose: Fourier octaves of x and y fed to its maps"
    )
    pose_candidates: int = field(
        64,
        min=1,
        limit=4096,
        help="pose: poses each context frame proposes (its nearest map latents) when localising",
    )
    pose_hypotheses: int = field(
        1,
        min=1,
        limit=256,
        help="pose: localisations kept apart from the context (the best-scoring paths whose "
        "last poses differ); the predicted frame is the mean of their decoded frames. 1: the "
        "single best path",
    )
    pose_offset: bool = field(
        False,
        help="pose: add to every render r(p) the mean over the context frames of z - r(p) along "
        "each hypothesis's path: where the look's latents of a pose lie from the source's, read "
        "from the context (no parameter; how a trained core is used)",
    )
    pose_offset_decay: float = field(
        1.0,
        min=0.0,
        max=1.0,
        help="pose, with pose_offset: the weight of the context frame k steps before the last "
        "in that mean is decay^k (1: every frame alike; lower: the frames whose poses lie "
        "nearest the ones predicted next count most, since a look's offset changes with the pose)",
    )
    pose_map: int = field(
        5000,
        min=1,
        limit=1_000_000,
        help="pose: D_T frames (latent and pose) the core keeps to localise with, evenly spaced "
        "over D_T; at most the source's D_T (data.source_transitions or data.transitions)",
    )
    look_dim: int = field(
        0,
        min=0,
        limit=4096,
        help="0: plain heads (the paper's); L > 0: the core also holds a look encoder (frame -> "
        "an L-vector) and per-channel scales and shifts of a template head computed from it, "
        "so one frame of a look gives its head (adapt.method zero-shot)",
    )
    look_film: Literal["head", "decoder"] = field(
        "head",
        help="family cores: which of the template head's convolutions the look vector scales "
        "and shifts: head (f and g: each look its own encoder) or decoder (g only: one encoder "
        "f for every look, so a pose's latent can only differ between looks through f_S)",
    )
    head_input: Literal["raw", "standardised"] = field(
        "raw",
        help="what every head's encoder f_X sees: raw (the frame, the paper's) or standardised "
        "(each frame's channels shifted to mean 0 and scaled to spread 1 first, taking out a "
        "look's tint and light; the decoder g_X puts them back)",
    )
    localiser: Literal["latents", "edges"] = field(
        "latents",
        help="pose family cores: what localises a context: latents (each frame's z against the "
        "map's) or edges (a key of each frame's Sobel edges from an encoder trained over the "
        "family's pose pairs, training.phase1.localiser_steps, against the map's keys; z is "
        "still what the core renders and the head draws)",
    )


#: ModelConfig keys only a pose core reads (left out of other cores' settings hashes)
POSE_KEYS = (
    "pose_frequencies", "pose_candidates", "pose_hypotheses", "pose_offset",
    "pose_offset_decay", "pose_map", "localiser",
)  # fmt: skip
#: Phase1Config keys only an edge localiser reads (left out of other cores' settings hashes)
LOCALISER_KEYS = (
    "localiser_steps", "localiser_lr", "localiser_batch", "localiser_looks",
    "localiser_transitions", "localiser_depth",
)  # fmt: skip


@dataclass(frozen=True)
class Phase1Config:
    """Phase I (eq. 4): the abstractor alone on D_O."""

    epochs: int = field(20, min=1, limit=10_000)
    batch_size: int = field(64, min=1, limit=65_536)
    lr: float = field(1e-3, min=0.0, help="peak learning rate (Adam)")
    schedule: Schedule = field("onecycle")
    kl_weight: float = field(0.1, min=0.0, help="weight of the KL term of eq. 4")
    free_nats: float = field(0.0, min=0.0, help="per-image KL floor below which KL is not pushed")
    family_epochs: int = field(
        6,
        min=0,
        limit=10_000,
        help="family cores: passes over the family's (look, pose) pairs after `epochs` on the "
        "source alone (see family_start)",
    )
    family_start: Literal["source", "scratch"] = field(
        "source",
        help="family cores: start the family pass from the source pass's abstractor (a latent "
        "that already carries the pose), or from scratch (no source pass); docs/results.md "
        "section 12 measures both",
    )
    translate_weight: float = field(
        1.0,
        min=0.0,
        help="family cores: weight of decoding one look's latent with another look's head "
        "into that look's frame of the same pose",
    )
    align_weight: float = field(
        1.0,
        min=0.0,
        help="family cores: weight of the alignment term between two looks' latent means of "
        "one pose",
    )
    pose_weight: float = field(
        0.0,
        min=0.0,
        help="family cores: weight of reading each frame's pose (x, y standardised over D_T, "
        "cos and sin of the angle) from its latent mean with one linear map shared by every "
        "look: a target that is the same in every look of a pose and that a collapsed latent "
        "cannot meet (0: off)",
    )
    align: Literal["mse", "contrastive", "cosine", "centred"] = field(
        "mse",
        help="family cores: the alignment term: mse (their squared distance), contrastive "
        "(InfoNCE: nearer than the batch's other poses, both ways), cosine (InfoNCE on the "
        "cosine similarity at temperature 0.1: scale-free, so shrinking the latent cannot meet "
        "it) or centred (cosine on the latents less the batch's mean latent, so a part every "
        "frame shares does not make every pair look alike)",
    )
    align_epochs: int = field(
        0,
        min=0,
        limit=10_000,
        help="family cores: passes over the family's (look, pose) pairs that train the look "
        "conditioner and f_S on the alignment term alone, before the family pass (0: none); "
        "needs align contrastive, cosine or centred, since a plain pull alone collapses the latent",
    )
    align_lr: float = field(
        3e-4,
        min=0.0,
        help="family cores: the alignment stage's constant learning rate (Adam); at 1e-3 the "
        "term alone collapsed f_S in a probe",
    )
    align_freeze: bool = field(
        False,
        help="family cores: after the alignment stage, keep what it trained frozen (f_S, the "
        "look encoder, the template's encoder and its FiLM maps): the family pass then trains "
        "only the decoders to render each look from the aligned latent (needs align_epochs > 0)",
    )
    localiser_steps: int = field(
        8000,
        min=1,
        limit=10_000_000,
        help="model.localiser edges: Adam steps of the cosine InfoNCE between the keys of two "
        "looks of one pose, over the family's pose pairs, after the family pass (in equal "
        "resumable epochs of at most 1000 steps: a count above 1000 that they do not divide "
        "rounds up by fewer steps than there are epochs)",
    )
    localiser_lr: float = field(3e-4, min=0.0, help="model.localiser edges: its constant rate")
    localiser_batch: int = field(
        32,
        min=2,
        limit=65_536,
        help="model.localiser edges: pose pairs per step (batch - 1 negatives each)",
    )
    localiser_looks: int = field(
        0,
        min=0,
        limit=4096,
        help="model.localiser edges: the looks its pose pairs come from: 0, the family's own; "
        "L >= 2, a family of L drawn with the family's seed and transitions (its first looks "
        "are the family's own, so L above family.looks adds looks the core's other parts never "
        "see)",
    )
    localiser_transitions: int = field(
        0,
        min=0,
        limit=10_000_000,
        help="model.localiser edges: the poses its pose pairs come from: 0, the family's "
        "family.transitions; P >= 2, the first P transitions of the source's D_T replayed in "
        "each of its looks (more poses than the family pass sees, for a key that holds on poses "
        "it never trained on)",
    )
    localiser_depth: float = field(
        0.0,
        min=0.0,
        help="model.localiser edges: weight of a geometry term beside its InfoNCE: a reader "
        "(two linear layers, dropped after training) regresses each pose's depth map (the "
        "engine's depth buffer, the same in every look: the pose alone fixes it) from the key; "
        "0, off",
    )
    family_partner: Literal["any", "source"] = field(
        "any",
        help="family cores: the second look of a pose pair: any other look of the family, or "
        "always the source (look 0), whose latent is then the anchor: the alignment term pulls "
        "the other look's latent onto it and not it onto the other, and the translation terms "
        "decode the source's latent in every look, which is what the pose core's render asks "
        "of a target's head",
    )


@dataclass(frozen=True)
class Phase2Config:
    """Phase II (eq. 5-7): the predictor on D_T, the abstractor frozen."""

    epochs: int = field(20, min=1, limit=10_000)
    batch_size: int = field(64, min=1, limit=65_536)
    lr: float = field(1e-3, min=0.0, help="peak learning rate (Adam)")
    schedule: Schedule = field("onecycle")
    beta: float = field(0.1, min=0.0, help="weight of L_raw in eq. 7")
    unroll: int = field(1, min=1, limit=1000, help="steps unrolled in latent space per sample")
    unroll_max: int | None = field(
        None,
        min=1,
        limit=1000,
        help="grow the unroll linearly from `unroll` to this over the first half of the "
        "updates, then hold it (a short-to-long schedule); null: always `unroll`",
    )
    feed: Literal["own", "teacher"] = field(
        "own",
        help="what the predictor is fed along a window: its own predictions (open loop) or "
        "the true latents (teacher forcing; every step's loss is then a one-step loss)",
    )
    context: int | None = field(
        None,
        min=1,
        limit=1000,
        help="latents the state is warmed on before the unroll; null: evaluation.context",
    )
    noise: float = field(
        0.0, min=0.0, help="std of Gaussian noise on the context latents (GameNGen-style)"
    )
    pixel_feedback: bool = field(
        False,
        help="own feed through pixels: decode, quantise (straight-through), encode each "
        "prediction before it is fed back, as the pixel unroll does at test time",
    )

    def __post_init__(self) -> None:
        if self.unroll_max is not None and self.unroll_max < self.unroll:
            raise ProtocolError(
                f"unroll_max: {self.unroll_max} is below unroll {self.unroll} (the unroll grows "
                "from unroll to unroll_max; null keeps it at unroll)"
            )

    @property
    def longest_unroll(self) -> int:
        return max(self.unroll, self.unroll_max or self.unroll)


@dataclass(frozen=True)
class TrainingConfig:
    phase1: Phase1Config = field(Phase1Config())
    phase2: Phase2Config = field(Phase2Config())


@dataclass(frozen=True)
class CurriculumStage:
    """One stage of the Oh et al. curriculum: a k-step objective, own predictions fed back."""

    steps: int = field(min=1, limit=1000)
    epochs: int = field(min=0, limit=10_000)
    lr: float = field(min=0.0)
    batch_size: int = field(min=1, limit=65_536)
    schedule: Schedule = field("constant")


def _oh_curriculum() -> list[CurriculumStage]:
    return [
        CurriculumStage(steps=1, epochs=10, lr=1e-4, batch_size=32),
        CurriculumStage(steps=3, epochs=2, lr=1e-5, batch_size=8),
        CurriculumStage(steps=5, epochs=2, lr=1e-5, batch_size=8),
    ]


@dataclass(frozen=True)
class BaselineConfig:
    """Oh et al. 2015 feed-forward model; the defaults are the paper-scale widths."""

    channels: list[int] = field(
        [64, 128, 128, 128],
        min_items=1,
        max_items=7,
        item_min=1,
        item_limit=4096,
        help="encoder conv widths",
    )
    kernels: list[int] = field(
        [8, 6, 6, 4], min_items=1, item_limit=64, help="even kernel sizes, stride 2"
    )
    hidden: int = field(2048, min=1, limit=65_536, help="width of the fully connected layers")
    factors: int = field(
        2048, min=1, limit=65_536, help="factors of the multiplicative action transform"
    )
    curriculum: list[CurriculumStage] = dataclasses.field(
        default_factory=_oh_curriculum, metadata={"min_items": 1}
    )
    finetune: list[CurriculumStage] | None = field(
        None, help="stages used to fine-tune on a new environment; default: the curriculum"
    )
    history: int = field(
        1,
        min=1,
        max=16,
        help="frames stacked as the model's input (Oh et al. published 4; 1 sees what TEM sees)",
    )
    oh_full: Literal["scratch", "finetuned"] = field(
        "scratch",
        help="the oh_full reference on a target: an Oh model trained from scratch on its D_T "
        "(scratch), or the fine-tuned chain's model right after that target (finetuned; "
        "also trained on the target's full D_T, warm-started, and saves one training per target)",
    )

    def __post_init__(self) -> None:
        if len(self.kernels) != len(self.channels):
            raise ProtocolError(
                f"kernels: expected {len(self.channels)} sizes (one per channel), "
                f"got {list(self.kernels)}"
            )
        for i, k in enumerate(self.kernels):
            if k < 2 or k % 2:
                raise ProtocolError(f"kernels[{i}]: expected an even size >= 2, got {k!r}")

    @property
    def finetune_stages(self) -> list[CurriculumStage]:
        return list(self.finetune) if self.finetune is not None else list(self.curriculum)


@dataclass(frozen=True)
class AdaptConfig:
    """Adaptation to a target (Algorithm 1): what trains Θ_Y, from how much target data."""

    method: str = field(
        "auto",
        choices=(
            "auto",
            "paper",
            "colour",
            "adversarial",
            "dynamics",
            "zero-shot",
            "look-fit",
            "decoder-fit",
        ),
        help="auto: the best method measured for the budget `transitions` (docs/results.md); "
        "paper: Algorithm 1 as published; colour: colour-map head, same loss; "
        "adversarial: the same loss plus CycleGAN's image discriminators; "
        "dynamics: a head taught by `transitions` target transitions; "
        "zero-shot: no training, the head a look-conditioned core makes from the target "
        "observation(s) (model.look_dim > 0); look-fit: that head with its look vector fitted "
        "to the target observation(s) by look_steps gradient steps (only the look vector trains); "
        "decoder-fit: that head with its decoder's per-channel shifts (the biases of its two "
        "convolutions) fitted to the target observation(s) by look_steps steps (the encoder "
        "and every weight kept)",
    )
    init: Literal["clone", "random"] = field("clone", help="Θ_Y starts as a copy of Θ_X or random")
    target_observations: int = field(
        1,
        min=1,
        limit=10_000_000,
        help="target observations used (the paper: one, o_0); never transitions",
    )
    transitions: int = field(
        0, min=0, limit=10_000_000, help="target transitions used (the paper: none)"
    )
    epochs: int = field(
        5, min=1, limit=10_000, help="passes over the source's D_O (Algorithm 1's outer loop)"
    )
    batch_size: int = field(32, min=1, limit=65_536, help="source observations per step")
    lr: float = field(1e-3, min=0.0, help="peak learning rate (Adam, one-cycle)")
    lambda_x: float = field(
        1.0, min=0.0, help="weight of L^Y_recons in eq. 11 (not used by dynamics or zero-shot)"
    )
    lambda_y: float = field(
        1.0,
        min=0.0,
        help="weight of L^X_recons in eq. 11; that term does not depend on Θ_Y, so it only "
        "scales the logged loss, never the head",
    )
    source_cycle: float = field(
        0.0,
        min=0.0,
        help="weight of the X->Y->X cycle over source batches (not in the paper; not used by "
        "dynamics or zero-shot)",
    )

    head: Literal["full", "colour"] = field(
        "full",
        help="dynamics and adversarial: train the whole head, or only colour maps around Θ_X",
    )
    latent_weight: float = field(
        1.0, min=0.0, help="dynamics: weight of the latent consistency term"
    )
    look_steps: int = field(
        200,
        min=1,
        limit=1_000_000,
        help="look-fit: Adam steps on the look vector; decoder-fit: on the decoder's shifts "
        "(peak rate `lr`, one-cycle)",
    )
    adversarial_weight: float = field(
        100.0,
        min=0.0,
        help="adversarial: weight w of the discriminator terms (eq. 11's losses sum over pixels)",
    )

    def __post_init__(self) -> None:
        if self.method in ("paper", "colour", "adversarial") and self.transitions:
            raise ProtocolError(
                f"transitions: method {self.method!r} adapts from observations only, "
                f"got {self.transitions}"
            )
        if self.method == "dynamics" and not self.transitions:
            raise ProtocolError("transitions: method 'dynamics' needs at least 1 transition")
        if self.init == "random" and (self.method == "colour" or self.head == "colour"):
            raise ProtocolError(
                "init: 'random' with colour maps (method 'colour' or head 'colour'): colour maps "
                "always wrap a copy of the source head, so a random start cannot be honoured"
            )


@dataclass(frozen=True)
class EvaluationConfig:
    """How models are scored (section IV-C); errors are MSE per pixel with pixels in [0, 1]."""

    unroll: Literal["pixel", "latent"] = field(
        "pixel", help="TEM's unroll in reports: through pixels (the paper's) or in latent space"
    )
    context: int = field(
        1,
        min=1,
        limit=1000,
        help="observed frames (with their actions) a model sees before it predicts K steps; "
        "1 is the paper's protocol",
    )
    unseen_looks: int = field(
        0,
        min=0,
        limit=4096,
        help="U further random looks nobody trained on (drawn like the family's, from a "
        "disjoint stream of the family seed), each given a head by adapt.method from its first "
        "observations (transitions for dynamics) and scored against copy-last and the "
        "unadapted baseline",
    )
    unseen_oh_full: bool = field(
        False,
        help="also train Oh from scratch on each unseen look's own data.transitions (as "
        "baseline.oh_full: scratch) and give TEM's error against it",
    )
    strips: int = field(3, min=0, limit=100, help="test trajectories shown in the strip PNG")
    strip_steps: int = field(
        10, min=1, limit=1000, help="steps shown per trajectory in the strip PNG"
    )


@dataclass(frozen=True)
class EnvSpec:
    """Everything ``make_env`` needs to re-create one environment; stored with each head."""

    name: str = field()
    scenario: str = field("my_way_home")
    appearance: Appearance = field(Appearance())
    frame_size: int = field(64, min=16, max=256)
    frame_skip: int = field(6, min=1, max=64)
    turn_degrees: float = field(30.0, min=1.0, max=180.0)

    def __post_init__(self) -> None:
        try:
            check_name(self.name)
        except InvalidNameError as exc:
            raise ProtocolError(f"name: {exc}") from None

    def to_dict(self) -> JsonObject:
        return to_mapping(self)

    @classmethod
    def from_dict(cls, data: Any, source: str = "env spec") -> EnvSpec:
        return from_mapping(cls, data, source=source)

    def spec_hash(self) -> str:
        """sha256 of what decides the frames (the name is not part of it)."""
        d = self.to_dict()
        d.pop("name")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class ProtocolFile:
    """The YAML's top level, exactly as written."""

    name: str = field(help="the protocol's name; reports and the store record it")
    sequence: list[SequenceEntry] = field(
        min_items=1, help="the environments in order; the first is the source"
    )
    seed: int = field(0, min=0, max=2**31 - 1, help="decides data, initialisation and shuffling")
    seeds: list[int] | None = field(
        None,
        min_items=1,
        max_items=100,
        item_min=0,
        item_limit=2**31 - 1,
        help="run the whole protocol once per seed (each in <out>/seed-<s>/) and report every "
        "headline number per seed and as mean ± std; null: the one `seed`",
    )
    scenario: str = field("my_way_home", help="a ViZDoom scenario bundled in the vizdoom wheel")
    data: DataConfig = field(DataConfig(), help="datasets and the action granularity")
    model: ModelConfig = field(ModelConfig(), help="TEM's sizes")
    training: TrainingConfig = field(TrainingConfig(), help="TEM's two training phases")
    baseline: BaselineConfig = field(BaselineConfig(), help="the Oh et al. 2015 baseline")
    adapt: AdaptConfig = field(AdaptConfig(), help="adaptation to each target (Algorithm 1)")
    evaluation: EvaluationConfig = field(EvaluationConfig(), help="how models are scored")
    device: Device = field(
        "auto", help="where models train and predict: auto (cuda when there is one), cpu, cuda"
    )

    def __post_init__(self) -> None:
        # the name becomes a folder (runs/<name>, runs/train-<name>-<env>): no separators
        try:
            check_name(self.name, "protocol name", kind="protocol")
        except InvalidNameError as exc:
            raise ProtocolError(f"name: {exc}") from None


@dataclass(frozen=True)
class Protocol:
    """A validated protocol; ``sequence`` lists EnvSpecs in order, the first is the source."""

    name: str
    seed: int
    scenario: str
    sequence: tuple[EnvSpec, ...]
    data: DataConfig
    model: ModelConfig
    training: TrainingConfig
    baseline: BaselineConfig
    adapt: AdaptConfig
    evaluation: EvaluationConfig
    source_file: str = ""
    device: Device = "auto"
    seeds: tuple[int, ...] = ()
    family: FamilyConfig | None = None

    @property
    def all_seeds(self) -> tuple[int, ...]:
        """The seeds a run covers: ``seeds``, or the one ``seed``."""
        return self.seeds or (self.seed,)

    def for_seed(self, seed: int) -> Protocol:
        """The protocol of one seed's run (what its run key and stored provenance record)."""
        return replace(self, seed=seed, seeds=())

    @property
    def source(self) -> EnvSpec:
        return self.sequence[0]

    @property
    def targets(self) -> tuple[EnvSpec, ...]:
        return self.sequence[1:]

    def env(self, name: str) -> EnvSpec:
        for spec in self.sequence:
            if spec.name == name:
                return spec
        known = ", ".join(s.name for s in self.sequence)
        raise ProtocolError(
            f"{self.source_file or self.name}: no environment {name!r} (known: {known})"
        )

    def transitions_of(self, name: str) -> int:
        """|D_T| of environment ``name``: ``data.source_transitions`` for the source where it
        is set, else ``data.transitions``."""
        if name == self.source.name and self.data.source_transitions is not None:
            return self.data.source_transitions
        return self.data.transitions

    def horizon(self, name: str) -> int:
        return self.data.horizon if name == self.source.name else self.data.target_horizon

    def test_steps(self, name: str) -> int:
        """Steps of ``name``'s test trajectories: the horizon after ``evaluation.context``
        observed frames (context - 1 steps among them)."""
        return self.horizon(name) + self.evaluation.context - 1

    @property
    def phase2_context(self) -> int:
        """The context phase II warms the state on (``phase2.context`` or the evaluation's)."""
        return self.training.phase2.context or self.evaluation.context

    def to_dict(self) -> JsonObject:
        d = to_mapping(self)
        d.pop("source_file")
        return d

    def settings_hash(self, *sections: str, omit: dict[str, tuple[str, ...]] | None = None) -> str:
        """sha256 over the named sections (and the seed): what decides a trained component.
        ``omit`` leaves keys out of a section (a key added later that decides nothing stored,
        so the hashes of runs made before it stay what they were)."""
        d = self.to_dict()
        if d["model"]["dynamics"] != "pose":  # the pose keys decide nothing for other cores
            for key in POSE_KEYS:
                d["model"].pop(key, None)
        if d["data"].get("source_transitions") is None:  # unset: every D_T as before it
            d["data"].pop("source_transitions", None)
        if d["model"].get("look_film") == "head":  # the default: every core as before it
            d["model"].pop("look_film", None)
        if d["model"].get("head_input") == "raw":  # the default: every core as before it
            d["model"].pop("head_input", None)
        if d["model"].get("pose_offset") is False:  # off, the default: as before it
            d["model"].pop("pose_offset", None)
        if d["model"].get("pose_offset_decay") == 1.0:  # the plain mean, the default: as before
            d["model"].pop("pose_offset_decay", None)
        if d["model"].get("localiser", "latents") == "latents":  # the default: as before it
            d["model"].pop("localiser", None)
            for key in LOCALISER_KEYS:
                d["training"]["phase1"].pop(key, None)
        if d["training"]["phase1"].get("localiser_transitions") == 0:  # the default: as before
            d["training"]["phase1"].pop("localiser_transitions", None)
        if d["training"]["phase1"].get("localiser_depth") == 0.0:  # off, the default: as before
            d["training"]["phase1"].pop("localiser_depth", None)
        if d["training"]["phase1"].get("pose_weight") == 0.0:  # off, the default: as before it
            d["training"]["phase1"].pop("pose_weight", None)
        if d["training"]["phase1"].get("family_partner") == "any":  # the default: as before it
            d["training"]["phase1"].pop("family_partner", None)
        if d["training"]["phase1"].get("align_epochs") == 0:  # off, the default: as before it
            d["training"]["phase1"].pop("align_epochs", None)
            d["training"]["phase1"].pop("align_lr", None)
        if d["training"]["phase1"].get("align_freeze") is False:  # off, the default
            d["training"]["phase1"].pop("align_freeze", None)
        if d["adapt"].get("look_steps") == 200:  # the default: every head as before it
            d["adapt"].pop("look_steps", None)
        for section, keys in (omit or {}).items():
            for key in keys:
                d[section].pop(key, None)
        chosen = {k: d[k] for k in ("seed", *sections)}
        return hashlib.sha256(json.dumps(chosen, sort_keys=True).encode()).hexdigest()

    def with_changes(self, **changes: Any) -> Protocol:
        """This protocol with whole sections (or top-level keys) replaced, validated as a file
        would be: each replaced section goes back through the file's checks of its keys, and
        the checks across sections run again, so a benchmark flag or a CLI option cannot build a
        protocol that loading its YAML would refuse."""
        where = self.source_file or self.name
        for key, value in changes.items():
            if dataclasses.is_dataclass(value) and not isinstance(value, type):
                from_mapping(type(value), to_mapping(value), source=where, path=key)
        changed = replace(self, **changes)
        _check_shapes(changed, where)
        return changed


def protocol_from_mapping(data: Any, source: str = "") -> Protocol:
    """Validate a parsed YAML mapping into a :class:`Protocol`."""
    raw = from_mapping(ProtocolFile, data, source=source)
    _check_shapes(raw, source)
    for i, s in enumerate(raw.seeds or ()):
        if (raw.seeds or []).index(s) != i:
            raise ProtocolError(f"{source}: seeds[{i}]: duplicate seed {s}")
    for i, e in enumerate(raw.sequence[1:], start=1):
        if e.family is not None:
            raise ProtocolError(
                f"{source}: sequence[{i}].family: only the source (the first entry) has a family"
            )
    family = raw.sequence[0].family
    if raw.adapt.method in ("zero-shot", "look-fit", "decoder-fit") and not raw.model.look_dim:
        raise ProtocolError(
            f"{source}: adapt.method: {raw.adapt.method} needs a look-conditioned core "
            "(model.look_dim > 0)"
        )
    if raw.model.localiser == "edges" and (
        raw.model.dynamics != "pose" or not raw.model.look_dim or family is None
        or family.looks < 2
    ):  # fmt: skip
        raise ProtocolError(
            f"{source}: model.localiser: edges localises a pose core (model.dynamics: pose) "
            "trained over a family of at least two looks (model.look_dim > 0 and "
            f"sequence[0].family), got dynamics {raw.model.dynamics}, look_dim "
            f"{raw.model.look_dim} and "
            + (f"a family of {family.looks}" if family is not None else "no source family")
        )
    if raw.training.phase1.localiser_transitions == 1:
        raise ProtocolError(
            f"{source}: training.phase1.localiser_transitions: 1 pose is no set to tell poses "
            "apart in; use 0 (the family's family.transitions) or at least 2"
        )
    if raw.training.phase1.localiser_looks == 1:
        raise ProtocolError(
            f"{source}: training.phase1.localiser_looks: 1 look has no pose pairs; use 0 (the "
            "family's own looks) or at least 2"
        )
    names = [e.name for e in raw.sequence]
    for i, n in enumerate(names):
        if names.index(n) != i:
            raise ProtocolError(f"{source}: sequence[{i}].name: duplicate environment name {n!r}")
    # the looks family.py generates (family.py: family_looks, unseen_looks) own their names
    generated = {f"unseen{i:02d}" for i in range(raw.evaluation.unseen_looks)}
    if family is not None:
        looks = [f"{names[0]}.look{i:02d}" for i in range(1, family.looks)]
        try:
            if looks:
                check_name(looks[-1], "a family look's name")  # the longest
        except InvalidNameError as exc:
            raise ProtocolError(
                f"{source}: sequence[0].name: too long for its family's looks ({exc})"
            ) from None
        generated |= set(looks)
    for i, n in enumerate(names):
        if n in generated:
            raise ProtocolError(
                f"{source}: sequence[{i}].name: {n!r} is the name of a generated look "
                "(family looks are <source>.lookNN, evaluation.unseen_looks are unseenNN)"
            )
    specs = tuple(
        EnvSpec(
            name=e.name,
            scenario=raw.scenario,
            appearance=e.appearance,
            frame_size=raw.data.frame_size,
            frame_skip=raw.data.frame_skip,
            turn_degrees=raw.data.turn_degrees,
        )
        for e in raw.sequence
    )
    return Protocol(
        name=raw.name,
        seed=raw.seed,
        scenario=raw.scenario,
        sequence=specs,
        data=raw.data,
        model=raw.model,
        training=raw.training,
        baseline=raw.baseline,
        adapt=raw.adapt,
        evaluation=raw.evaluation,
        source_file=source,
        device=raw.device,
        seeds=tuple(raw.seeds or ()),
        family=family,
    )


def _check_shapes(raw: ProtocolFile | Protocol, source: str) -> None:
    """Sizes that must agree with each other: the frame is halved exactly by every conv
    (and the alignment stage's term, which must not be one that collapses alone)."""
    where = f"{source}: " if source else ""
    phase1 = raw.training.phase1
    if phase1.align_epochs > 0 and phase1.align == "mse":
        raise ProtocolError(
            f"{where}training.phase1.align_epochs: an alignment stage needs align contrastive, "
            "cosine or centred (a squared-distance pull alone collapses the latent), got align mse"
        )
    if phase1.align_freeze and phase1.align_epochs == 0:
        raise ProtocolError(
            f"{where}training.phase1.align_freeze: there is no alignment stage to keep "
            "(align_epochs is 0)"
        )
    size = raw.data.frame_size
    n = len(raw.model.core_channels) + 1  # the head's stride-2 conv, then each shared one
    if size % 2**n:
        raise ProtocolError(
            f"{where}model.core_channels: {n - 1} shared convs need data.frame_size divisible "
            f"by {2**n}, got frame_size {size}"
        )
    m = len(raw.baseline.channels)
    if size % 2**m:
        raise ProtocolError(
            f"{where}baseline.channels: {m} stride-2 convs need data.frame_size divisible by "
            f"{2**m}, got frame_size {size}"
        )
    # the Oh model trains on stacks of `history` true frames; a shorter context would score it
    # on stacks padded by repeating o_0, an input it never saw
    if raw.evaluation.context < raw.baseline.history:
        raise ProtocolError(
            f"{where}evaluation.context: {raw.evaluation.context} observed frames are fewer than "
            f"baseline.history ({raw.baseline.history}), the frames the Oh model is trained on"
        )
    # adaptation draws on a target's D_T (data.transitions of them); refused before the source
    # trains, not after it
    for key, count in (
        ("adapt.transitions", raw.adapt.transitions),
        ("adapt.target_observations", raw.adapt.target_observations),
    ):
        if count > raw.data.transitions:
            raise ProtocolError(
                f"{where}{key}: {count} is more than a target's D_T holds "
                f"(data.transitions: {raw.data.transitions})"
            )
    source_d_t = raw.data.source_transitions or raw.data.transitions
    if raw.model.dynamics == "pose" and raw.model.pose_map > source_d_t:
        which = "source_transitions" if raw.data.source_transitions else "transitions"
        raise ProtocolError(
            f"{where}model.pose_map: {raw.model.pose_map} map entries are more than the "
            f"source's D_T holds (data.{which}: {source_d_t})"
        )
    # every training window lies inside one exploring episode of D_T
    episode = min(raw.data.explore.episode_steps, raw.data.transitions)
    p2 = raw.training.phase2
    context = p2.context or raw.evaluation.context
    windows = [("training.phase2", context - 1 + p2.longest_unroll, "context - 1 + the unroll")]
    for key in ("curriculum", "finetune"):
        for i, stage in enumerate(getattr(raw.baseline, key) or ()):
            windows.append(
                (f"baseline.{key}[{i}].steps", stage.steps + raw.baseline.history - 1, "steps")
            )
    for key, length, what in windows:
        if length > episode:
            raise ProtocolError(
                f"{where}{key}: a training window of {length} transitions ({what}) is longer "
                f"than an exploring episode of D_T ({episode}: data.explore.episode_steps, at "
                "most data.transitions)"
            )
    if os.environ.get(NO_LIMITS_VAR) == "1":
        return
    for key, count in (
        ("model", _tem_parameters(raw.model, size)),
        ("baseline", _oh_parameters(raw.baseline, size)),
    ):
        if count > MAX_PARAMETERS:
            raise ProtocolError(
                f"{where}{key}: about {count:.3g} parameters, above the sanity limit "
                f"{MAX_PARAMETERS:.0e} (set {NO_LIMITS_VAR}=1 to lift it if you mean it)"
            )


def _tem_parameters(m: ModelConfig, size: int) -> int:
    """TEM's weights, roughly (convs, the latent projections, the predictor)."""
    chans = [m.head_channels, *m.core_channels]
    convs = 3 * m.head_channels * 16 + sum(a * b * 16 for a, b in itertools.pairwise(chans))
    side = size // 2 ** len(chans)
    fc = chans[-1] * side * side * 3 * m.latent_dim
    predictor = m.predictor_factors * (2 * m.latent_dim + 16) + m.predictor_hidden * (
        2 * m.latent_dim
    )
    return 2 * convs + fc + predictor


def _oh_parameters(b: BaselineConfig, size: int) -> int:
    chans = [3, *b.channels]
    convs = sum(a * c * k * k for a, c, k in zip(chans[:-1], chans[1:], b.kernels, strict=True))
    side = size // 2 ** len(b.channels)
    return 2 * convs + 2 * chans[-1] * side * side * b.hidden + 3 * b.hidden * b.factors


class _ProtocolLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing duplicate keys and nesting deeper than MAX_DEPTH."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            return super().compose_node(parent, index)
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise _Refused(f"line {mark.line + 1}: nested deeper than {MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                line = key_node.start_mark.line + 1
                try:
                    first = seen.get(key)
                except TypeError:
                    continue  # an unhashable key; the constructor reports it
                if first is not None:
                    raise _Refused(
                        f"line {line}: duplicate key {excerpt(key, 40)} (first at line {first})"
                    )
                seen[key] = line
        return super().construct_mapping(node, deep=deep)


class _Refused(Exception):
    """A YAML document the protocol reader refuses (a message without the file name)."""


def _expanded_size(node: Any) -> int:
    """How many values ``node`` stands for, each alias counted as the whole of its target.

    Counting stops at MAX_NODES (a few aliases nested in each other stand for billions).
    """
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(n: Any) -> int:
        key = id(n)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise _Refused(f"line {n.start_mark.line + 1}: an alias refers to itself")
        active.add(key)
        total = 1
        if isinstance(n, yaml.SequenceNode):
            children = n.value
        elif isinstance(n, yaml.MappingNode):
            children = [c for pair in n.value for c in pair]
        else:
            children = []
        for child in children:
            total += size(child)
            if total > MAX_NODES:
                break
        active.discard(key)
        sizes[key] = min(total, MAX_NODES + 1)
        return sizes[key]

    return size(node)


def parse_yaml(text: str, source: str) -> Any:
    """The YAML document in ``text``, or ProtocolError naming ``source`` and the line."""
    if len(text) > MAX_FILE_BYTES:
        raise ProtocolError(
            f"{source}: {len(text)} characters, more than a protocol needs ({MAX_FILE_BYTES})"
        )
    loader = None
    try:
        loader = _ProtocolLoader(text)
        node = loader.get_single_node()
        if node is None:
            return None
        if _expanded_size(node) > MAX_NODES:
            raise _Refused(f"aliases expand to more than {MAX_NODES} values")
        return loader.construct_document(node)
    except _Refused as exc:
        raise ProtocolError(f"{source}: not accepted as a protocol: {exc}") from None
    except yaml.YAMLError as exc:
        raise ProtocolError(f"{source}: not valid YAML ({excerpt(str(exc), 300)})") from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer of 5000 digits
        raise ProtocolError(f"{source}: not valid YAML ({excerpt(str(exc), 200)})") from None
    finally:
        if loader is not None:
            loader.dispose()


def load_protocol(path: str | Path) -> Protocol:
    """Read, parse and validate a protocol YAML file."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ProtocolError(f"{path}: larger than a protocol needs ({MAX_FILE_BYTES} bytes)")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProtocolError(f"{path}: no such protocol file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProtocolError(f"{path}: cannot read protocol file ({exc})") from None
    data = parse_yaml(text, str(path))
    if not isinstance(data, dict):
        raise ProtocolError(f"{path}: <top level>: expected a mapping, got {excerpt(data)}")
    return protocol_from_mapping(data, source=str(path))


def keys_markdown() -> str:
    """The table of every protocol key, its type, default and meaning (docs/protocols.md).

    ``python -m tem_continual.protocol`` prints it; a test checks the doc holds it verbatim.
    """
    from tem_continual.typed import describe

    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for path, tp, default, help_text in describe(ProtocolFile):
        cell = default.replace("|", "\\|")
        lines.append(
            f"| `{path}` | {tp.replace('|', 'or')} | `{cell}` | {help_text} |"
            if default
            else f"| `{path}` | {tp.replace('|', 'or')} | | {help_text} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(keys_markdown(), end="")
