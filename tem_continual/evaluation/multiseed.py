"""Several seeds of one protocol: every headline number per seed and as mean ± std.

A protocol with ``seeds: [0, 1, 2]`` runs once per seed (each a complete run with its own
report in ``<out>/seed-<s>/``); :func:`summarise` reads those reports and gives forgetting, the
last one-step row, the transfer table (mean K-step error per model and TEM's ratios) and the
K-step curves as :class:`Spread` values, and :func:`write_summary` writes ``report.json`` and a
``report.md`` whose tables show mean ± std and whose curves carry ± std bands. The standard
deviation is the sample one (n - 1); with one seed it is 0.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tem_continual.atomic import write_atomic
from tem_continual.evaluation.plots import save_figure
from tem_continual.evaluation.records import Report, UnseenLook, to_json
from tem_continual.evaluation.report import METRIC
from tem_continual.typed import field

MODELS = ("tem", "oh_full", "oh_unadapted", "copy_last", "finetuned")


@dataclass(frozen=True)
class Spread:
    """One number over seeds."""

    mean: float = field()
    std: float = field()
    per_seed: list[float] = field()

    @classmethod
    def of(cls, values: list[float]) -> Spread:
        a = np.asarray(values, dtype=np.float64)
        std = float(a.std(ddof=1)) if len(a) > 1 else 0.0
        return cls(mean=float(a.mean()), std=std, per_seed=[float(v) for v in a])

    def text(self, fmt: str = ".5f") -> str:
        return f"{self.mean:{fmt}} ± {self.std:{fmt}}"


@dataclass(frozen=True)
class SeedSummary:
    """report.json of a multi-seed run."""

    protocol: str = field()
    metric: str = field()
    seeds: list[int] = field()
    envs: list[str] = field()
    forgetting: dict[str, dict[str, Spread]] = field(help="model -> env -> forgetting")
    bit_identical: dict[str, bool] = field(help="TEM's predictions identical in every seed")
    one_step_last: dict[str, dict[str, Spread]] = field(help="model -> env -> after the last step")
    transfer: dict[str, dict[str, Spread]] = field(help="target -> mean K-step per model, ratios")
    kstep: dict[str, dict[str, list[Spread]]] = field(help="model -> env -> curve over k")
    unseen: dict[str, Spread] = field(
        {}, help="evaluation.unseen_looks: per seed over its looks (unseen_over_looks)"
    )


def unseen_over_looks(per_seed: list[dict[str, UnseenLook]]) -> dict[str, Spread]:
    """Claim C2 over unseen looks, as a spread over seeds of per-seed figures: the mean over the
    seed's looks of each TEM ratio and the share of its looks that pass each bar (below
    copy-last, below the unadapted Oh model, within 1.25x of Oh from scratch where every look
    of every seed has it). Empty when a seed has no unseen looks."""
    if not per_seed or not all(per_seed):
        return {}
    figures: dict[str, list[float]] = {}

    def add(name: str, values: list[float]) -> None:
        figures.setdefault(name, []).append(float(np.mean(values)))

    full = all(u.tem_to_oh_full is not None for looks in per_seed for u in looks.values())
    for looks in per_seed:
        rows = list(looks.values())
        add("tem_to_copy_last", [u.tem_to_copy_last for u in rows])
        add("below_copy_last", [u.tem_to_copy_last < 1 for u in rows])
        add("tem_to_oh_unadapted", [u.tem_to_oh_unadapted for u in rows])
        add("below_oh_unadapted", [u.tem_to_oh_unadapted < 1 for u in rows])
        if full:
            ratios = [u.tem_to_oh_full for u in rows if u.tem_to_oh_full is not None]
            add("tem_to_oh_full", ratios)
            add("within_1.25_oh_full", [r <= 1.25 for r in ratios])
    return {name: Spread.of(values) for name, values in figures.items()}


def summarise(reports: dict[int, Report]) -> SeedSummary:
    """The spread over seeds of each headline number of the per-seed reports."""
    seeds = sorted(reports)
    first = reports[seeds[0]]
    envs = first.envs
    rs = [reports[s] for s in seeds]

    def over(get) -> Spread:
        return Spread.of([get(r) for r in rs])

    forgetting = {
        m: {e: over(lambda r, m=m, e=e: r.forgetting[m][e]) for e in envs}
        for m in ("tem", "finetuned")
    }
    last = {
        m: {e: over(lambda r, m=m, j=j: r.one_step[m][-1][j]) for j, e in enumerate(envs)}
        for m in ("tem", "finetuned")
    }
    transfer: dict[str, dict[str, Spread]] = {}
    for e in envs[1:]:
        row = {m: over(lambda r, m=m, e=e: r.transfer[e].mean_kstep[m]) for m in MODELS}
        for ratio in ("tem_to_oh_full", "tem_to_copy_last", "tem_to_oh_unadapted"):
            row[ratio] = over(lambda r, e=e, ratio=ratio: getattr(r.transfer[e], ratio))
        transfer[e] = row
    kstep = {
        m: {
            e: [
                over(lambda r, m=m, e=e, k=k: r.kstep[m][e][k])
                for k in range(len(first.kstep[m][e]))
            ]
            for e in envs
        }
        for m in MODELS
    }
    return SeedSummary(
        protocol=first.protocol,
        metric=METRIC,
        seeds=seeds,
        envs=envs,
        forgetting=forgetting,
        bit_identical={e: all(r.bit_identical["tem"][e] for r in rs) for e in envs},
        one_step_last=last,
        transfer=transfer,
        kstep=kstep,
        unseen=unseen_over_looks([r.unseen for r in rs]),
    )


def _plot_bands(summary: SeedSummary, env: str, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(5.6, 3.6), dpi=110)
    for m in MODELS:
        curve = summary.kstep[m][env]
        mean = np.array([c.mean for c in curve])
        std = np.array([c.std for c in curve])
        ks = np.arange(1, len(curve) + 1)
        ax.plot(ks, mean, label=m)
        ax.fill_between(ks, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("prediction step k")
    ax.set_ylabel("MSE per pixel")
    ax.set_title(f"{env}: K-step error, mean ± std over seeds {summary.seeds}", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def write_summary(summary: SeedSummary, out: Path) -> tuple[Path, Path]:
    """report.json (every number per seed and as mean ± std) and report.md with bands."""
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "report.json"
    write_atomic(
        json_path, (json.dumps(to_json(summary), indent=1, sort_keys=True) + "\n").encode()
    )
    seeds = ", ".join(str(s) for s in summary.seeds)
    lines = [
        f"# Continual prediction: protocol `{summary.protocol}`, seeds {seeds}",
        "",
        f"Errors are {summary.metric}; every cell is mean ± std over the n = "
        f"{len(summary.seeds)} seeds (sample std, n - 1). "
        "Each seed's own report is in `seed-<s>/report.md`.",
        "",
        "## Forgetting (one-step; positive = worse)",
        "",
        "| environment | TEM | TEM bit-identical in every seed | Oh fine-tuned |",
        "|---|---|---|---|",
    ]
    for e in summary.envs:
        lines.append(
            f"| {e} | {summary.forgetting['tem'][e].text('+.6f')} | {summary.bit_identical[e]} "
            f"| {summary.forgetting['finetuned'][e].text('+.6f')} |"
        )
    lines += [
        "",
        "## Transfer to the targets (mean K-step error)",
        "",
        "| target | TEM | Oh full | Oh unadapted | copy last | TEM / Oh full | TEM / copy last |",
        "|---|---|---|---|---|---|---|",
    ]
    for e, row in summary.transfer.items():
        lines.append(
            f"| {e} | {row['tem'].text()} | {row['oh_full'].text()} | "
            f"{row['oh_unadapted'].text()} | {row['copy_last'].text()} | "
            f"{row['tem_to_oh_full'].text('.2f')} | {row['tem_to_copy_last'].text('.2f')} |"
        )
    lines.append("")
    if summary.unseen:
        lines += [
            "## Looks nobody trained on (evaluation.unseen_looks)",
            "",
            "Per seed: the mean over its looks of each ratio, or the share of its looks that "
            "pass; then mean ± std over the seeds.",
            "",
            "| figure | mean ± std | per seed |",
            "|---|---|---|",
        ]
        for name, spread in summary.unseen.items():
            per = ", ".join(f"{v:.2f}" for v in spread.per_seed)
            lines.append(f"| {name} | {spread.text('.2f')} | {per} |")
        lines.append("")
    for e in summary.envs:
        name = f"kstep-{e}.png"
        _plot_bands(summary, e, out / "figures" / name)
        lines += [f"### {e}", "", f"![{e}](figures/{name})", ""]
    md_path = out / "report.md"
    write_atomic(md_path, ("\n".join(lines) + "\n").encode())
    return json_path, md_path
