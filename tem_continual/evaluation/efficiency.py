"""The data-efficiency curve: target error against the number of target transitions.

``benchmarks/adaptation.py`` produces one row per (target, method, budget); this module turns
those rows into the curve a reader wants (TEM head against the Oh baseline fine-tuned on the
same transitions, with the source error each leaves behind) and attaches it to a run's report.
Errors are MSE per pixel, pixels in [0, 1].
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from tem_continual.errors import TemContinualError
from tem_continual.evaluation.plots import save_figure
from tem_continual.evaluation.records import EfficiencyCurve, OhCurve, SweepRow


def summarise(rows: list[SweepRow]) -> dict[str, EfficiencyCurve]:
    """Per target: TEM's mean K-step error per method and budget, the Oh model fine-tuned on the
    same budget and its source error afterwards, and the references, from one seed's sweep
    rows (a run's report is one seed's; several would overwrite each other here)."""
    seeds = sorted({r.seed for r in rows})
    if len(seeds) > 1:
        raise TemContinualError(
            f"data-efficiency curve of a report: rows of seeds {seeds}; give one seed's rows"
        )
    tem: dict[str, dict[str, dict[str, float]]] = {}
    oh: dict[str, dict[str, float]] = {}
    after: dict[str, dict[str, float]] = {}
    refs: dict[str, dict[str, float]] = {}
    for r in rows:
        if r.target not in refs:
            ref = {"copy_last": r.copy_last, "oh_full": r.oh_full, "oh_unadapted": r.oh_unadapted}
            refs[r.target] = {k: c.mean_kstep for k, c in ref.items() if c is not None}
            tem[r.target], oh[r.target], after[r.target] = {}, {}, {}
        tem[r.target].setdefault(r.method, {})[str(r.budget)] = r.tem.mean_kstep
        if r.oh_finetuned is not None:
            oh[r.target][str(r.budget)] = r.oh_finetuned.mean_kstep
            after[r.target][str(r.budget)] = r.oh_finetuned.source_one_step_after
    return {
        env: EfficiencyCurve(
            tem=tem[env], oh_finetuned=oh[env], oh_source_after=after[env], references=refs[env]
        )
        for env in refs
    }


def _by_budget(pairs: list[tuple[int, float]]) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Budgets in order with the mean and the sample std (0 for one value) of their values."""
    groups: dict[int, list[float]] = {}
    for budget, value in pairs:
        groups.setdefault(budget, []).append(value)
    xs = sorted(groups)
    means = np.array([np.mean(groups[x]) for x in xs])
    stds = np.array([np.std(groups[x], ddof=1) if len(groups[x]) > 1 else 0.0 for x in xs])
    return xs, means, stds


def _line(ax: Any, pairs: list[tuple[int, float]], style: str, **kw: Any) -> None:
    xs, mean, std = _by_budget(pairs)
    (line,) = ax.plot(xs, mean, style, **kw)
    if std.any():  # rows of several seeds: a band of one std
        ax.fill_between(xs, mean - std, mean + std, color=line.get_color(), alpha=0.15)


def oh_points(rows: list[SweepRow]) -> list[tuple[int, OhCurve]]:
    """(budget, the Oh model fine-tuned on it) once per seed and budget: every method's row of
    a (seed, budget) carries the same model, and counting it per method would narrow the band
    (a std over copies, not over seeds)."""
    once = {(r.seed, r.budget): r.oh_finetuned for r in rows if r.oh_finetuned is not None}
    return [(budget, curve) for (_, budget), curve in once.items()]


def plot_curve(rows: list[SweepRow], path: Path) -> Path:
    """One panel per target: TEM heads and Oh fine-tuned against N (log axis; N = 0 at 1).
    Rows of several seeds are drawn as their mean with a band of one sample std."""
    targets = list(dict.fromkeys(r.target for r in rows))
    seeds = sorted({r.seed for r in rows})
    fig, axes = plt.subplots(
        1, len(targets), figsize=(5 * len(targets), 3.8), dpi=110, squeeze=False
    )
    for ax, env in zip(axes[0], targets, strict=True):
        mine = [r for r in rows if r.target == env]
        for name in sorted({r.method for r in mine if r.budget > 0}):
            dyn = [(r.budget, r.tem.mean_kstep) for r in mine if r.method == name]
            _line(ax, dyn, "o-", label=f"TEM head ({name})")
        oh = oh_points(mine)
        for attr, style, label in (
            ("mean_kstep", "s-", "Oh fine-tuned"),
            ("source_one_step_after", "s:", "Oh: source 1-step error after"),
        ):
            if oh:
                _line(ax, [(n, getattr(c, attr)) for n, c in oh], style, color="k", label=label)
        for name in sorted({r.method for r in mine if r.budget == 0}):
            values = [r.tem.mean_kstep for r in mine if r.budget == 0 and r.method == name]
            ax.errorbar(
                [1],
                [np.mean(values)],
                yerr=[np.std(values, ddof=1)] if len(values) > 1 else None,
                marker="*",
                markersize=9,
                linestyle="none",
                label=name,
            )
        for key, style in (("copy_last", "--"), ("oh_full", "-."), ("oh_unadapted", ":")):
            per_seed = {r.seed: getattr(r, key) for r in mine if getattr(r, key) is not None}
            curves = list(per_seed.values())
            if curves:
                level = float(np.mean([c.mean_kstep for c in curves]))
                ax.axhline(level, linestyle=style, color="grey", linewidth=1)
                ax.annotate(key, (1, level), fontsize=7, color="grey")
        ax.set_xscale("log")
        ax.set_xlabel("target transitions N (0 plotted at 1)")
        ax.set_ylabel("mean K-step MSE per pixel")
        ax.set_title(env if len(seeds) == 1 else f"{env} ({len(seeds)} seeds, mean ± std)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, path)


def attach_to_report(run_dir: Path, rows: list[SweepRow]) -> bool:
    """Add the curve to ``run_dir``'s report (report.json key ``data_efficiency`` and a section
    of report.md). Returns False when the run has no report yet."""
    from tem_continual.evaluation.report import read_report, write_report

    path = run_dir / "report.json"
    if not path.exists():
        return False
    report = read_report(path).with_efficiency(summarise(rows))
    plot_curve(rows, run_dir / "figures" / "data_efficiency.png")
    write_report(report, run_dir)
    return True
