"""Typed records of a continual run: what the runner writes, the report reads and the CLI prints.

One step of Algorithm 2 leaves one :class:`StepRecord` (``<out>/steps/step-<i>.json``); one
evaluation of a model on an environment is an :class:`EnvScore`; the reference predictors of a
target are :class:`References`. They are frozen dataclasses read and written through
``typed.py``, so a renamed or missing key fails where the file is read, naming the file and the
key, not far away at report time. The JSON layout is the one earlier versions wrote, so older
run folders load; one that does not is refused with a message saying how to redo it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

from tem_continual.errors import ProtocolError, TemContinualError
from tem_continual.typed import JsonObject, field, from_mapping, to_mapping

T = TypeVar("T")


@dataclass(frozen=True)
class EnvScore:
    """One model on one environment's test trajectories (MSE per pixel in [0, 1])."""

    kstep: list[float] = field(help="MSE at prediction step k = 1..K, mean over trajectories")
    kstep_psnr: list[float] = field(help="PSNR (dB) per step")
    kstep_ssim: list[float] = field(help="SSIM per step")
    one_step: float = field(help="one-step MSE over every test transition")
    one_step_psnr: float = field()
    one_step_ssim: float = field()
    mean_kstep: float = field(help="mean of ``kstep``")
    predictions_sha256: str = field(help="sha256 of the predicted uint8 frames")


@dataclass(frozen=True)
class References:
    """The predictors a target's TEM head is measured against."""

    copy_last: EnvScore = field(help="the last observed frame, repeated")
    oh_full: EnvScore = field(help="Oh et al. trained on the target's D_T (baseline.oh_full)")
    oh_unadapted: EnvScore = field(help="the source Oh model, never shown the target")
    mean_image: EnvScore | None = field(
        None,
        help="the mean of the environment's D_T frames at every step (the blur a squared "
        "loss drifts to); absent from records written before it",
    )


@dataclass(frozen=True)
class StepScores:
    """After one step: every environment so far, TEM (from the store) and the fine-tuned Oh."""

    tem: dict[str, EnvScore] = field()
    finetuned: dict[str, EnvScore] = field()
    references: References = field(help="the references on this step's environment")


@dataclass(frozen=True)
class Alignment:
    """Latent alignment over pose-paired frames (evaluation/alignment.py)."""

    latent: float = field()
    latent_chance: float = field()
    translation: float = field()
    translation_identity: float = field()
    retrieval: float = field()
    retrieval_chance: float = field()
    pairs: float = field()


@dataclass(frozen=True)
class StepRecord:
    """Step i of Algorithm 2: which head was stored, how long each phase took, the scores."""

    env: str = field()
    step: int = field(min=0)
    core_id: str = field()
    tem_version: int = field(min=1)
    seconds: dict[str, float] = field({})
    scores: StepScores | None = field(None, help="None until the step is re-tested")
    alignment: Alignment | None = field(None, help="targets only")
    tem_reused: bool | None = field(None, help="source only: the core came from the store")

    def with_scores(self, scores: StepScores, alignment: Alignment | None) -> StepRecord:
        return replace(self, scores=scores, alignment=alignment)

    def with_seconds(self, **extra: float) -> StepRecord:
        return replace(self, seconds={**self.seconds, **extra})

    @property
    def scored(self) -> StepScores:
        if self.scores is None:
            raise TemContinualError(f"step {self.step} ({self.env}) has not been re-tested yet")
        return self.scores


def to_json(record: Any) -> JsonObject:
    """The plain JSON form of a record; a record's fields that are None are left out (they
    read back as their default), while a None inside a free-form mapping stays a null."""
    return _plain(record)


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: _plain(v)
            for f in dataclasses.fields(value)
            if (v := getattr(value, f.name)) is not None
        }
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return to_mapping(value)


def from_json(cls: type[T], data: Any, source: str) -> T:
    """Validate ``data`` into ``cls``; errors name ``source`` and the key path."""
    try:
        return from_mapping(cls, data, source=source)
    except ProtocolError as exc:
        raise TemContinualError(
            f"{exc} (written by another version of tem-continual?); "
            f"remove that file or its run folder and run again to redo it"
        ) from None


def read_record(cls: type[T], path: Path) -> T:
    """Read one record file written by :func:`write_record`'s JSON form."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise TemContinualError(f"{path}: unreadable record ({exc}); remove it to redo") from None
    return from_json(cls, data, str(path))


@dataclass(frozen=True)
class Transfer:
    """A target's mean K-step error per model and TEM's ratios to the references."""

    mean_kstep: dict[str, float] = field()
    tem_to_oh_full: float = field()
    tem_to_copy_last: float = field()
    tem_to_oh_unadapted: float = field()


@dataclass(frozen=True)
class UnseenLook:
    """A look nobody trained on (``evaluation.unseen_looks``): its zero-interaction head's
    K-step curve against copy-last and the source Oh model, never shown the look."""

    appearance: JsonObject = field(help="the drawn textures and light")
    method: str = field(help="the adaptation method that made the head")
    kstep: dict[str, list[float]] = field(
        help="tem, copy_last, oh_unadapted (and oh_full) -> K-step curve"
    )
    mean_kstep: dict[str, float] = field()
    tem_to_copy_last: float = field()
    tem_to_oh_unadapted: float = field()
    tem_to_oh_full: float | None = field(
        None, help="against Oh from scratch on the look (evaluation.unseen_oh_full), else None"
    )


@dataclass(frozen=True)
class HeadSize:
    version: int = field(min=1)
    params: int = field(min=0)


@dataclass(frozen=True)
class AdaptationSummary:
    """How the targets' heads were adapted (``adapt`` with ``auto`` resolved)."""

    head: str = field("full")
    method: str = field("?")
    target_observations: int = field(1)
    transitions: int = field(0)


@dataclass(frozen=True)
class EfficiencyCurve:
    """One target's data-efficiency curve (benchmarks/adaptation.py --run)."""

    tem: dict[str, dict[str, float]] = field(help="method -> budget -> mean K-step MSE")
    oh_finetuned: dict[str, float] = field(help="budget -> mean K-step MSE")
    oh_source_after: dict[str, float] = field(help="budget -> source one-step MSE afterwards")
    references: dict[str, float] = field(help="copy_last, oh_full, oh_unadapted mean K-step")


@dataclass(frozen=True)
class Report:
    """report.json: everything the report shows, computed from the step records."""

    protocol: str = field()
    metric: str = field()
    envs: list[str] = field()
    one_step: dict[str, list[list[float | None]]] = field(help="model -> M[after step][env]")
    kstep: dict[str, dict[str, list[float]]] = field(help="model -> env -> K-step curve")
    forgetting: dict[str, dict[str, float]] = field()
    bit_identical: dict[str, dict[str, bool]] = field()
    alignment: dict[str, Alignment] = field()
    transfer: dict[str, Transfer] = field()
    adaptation: AdaptationSummary = field()
    heads: dict[str, HeadSize] = field()
    core_params: int = field(min=0)
    seconds: dict[str, float] = field()
    data_efficiency: dict[str, EfficiencyCurve] | None = field(None)
    unroll: str = field("pixel", choices=("pixel", "latent"), help="TEM's K-step unroll")
    unseen: dict[str, UnseenLook] = field({}, help="evaluation.unseen_looks: look -> scores")

    def with_efficiency(self, curve: dict[str, EfficiencyCurve]) -> Report:
        return replace(self, data_efficiency=curve)


@dataclass(frozen=True)
class Curve:
    """The short form of an :class:`EnvScore` the adaptation sweep keeps per row."""

    one_step: float = field()
    mean_kstep: float = field()
    last_step: float = field()
    kstep: list[float] = field([], help="the K-step curve (rows before 2026-12 kept none)")

    @classmethod
    def of(cls, s: EnvScore) -> Curve:
        return cls(s.one_step, s.mean_kstep, s.kstep[-1] if s.kstep else 0.0, s.kstep)


@dataclass(frozen=True)
class OhCurve(Curve):
    """The source Oh model fine-tuned on the row's budget, and its source error afterwards."""

    source_one_step_after: float = field(0.0)
    seconds: float = field(0.0)


@dataclass(frozen=True)
class SweepRow:
    """One (target, method, budget) of the adaptation sweep (sweep.py)."""

    target: str = field()
    method: str = field(help="adapt.method, ':colour' for the colour-map head variant")
    budget: int = field(min=0, help="target transitions the head saw (0: one observation)")
    tem: Curve = field()
    alignment: Alignment = field()
    seconds: float = field()
    tem_source_unchanged: bool = field(help="the source's predictions stayed bit-identical")
    copy_last: Curve | None = field(None)
    oh_unadapted: Curve | None = field(None)
    oh_full: Curve | None = field(None)
    oh_finetuned: OhCurve | None = field(None, help="budget > 0: Oh fine-tuned on the same data")
    seed: int = field(0, min=0, help="the protocol seed of the run the row was measured in")

    def with_references(self, refs: dict[str, Curve], oh: OhCurve | None) -> SweepRow:
        return replace(self, oh_finetuned=oh, **refs)

    def to_oh_full(self) -> float:
        if self.oh_full is None:
            raise TemContinualError(f"{self.target} {self.method}: row has no oh_full reference")
        return self.tem.mean_kstep / max(self.oh_full.mean_kstep, 1e-12)
