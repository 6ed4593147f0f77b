"""The data-efficiency curve: target error against the number of target transitions.

``benchmarks/adaptation.py`` produces one row per (target, method, budget); this module turns
those rows into the curve a reader wants (TEM head against the Oh baseline fine-tuned on the
same transitions, with the source error each leaves behind) and attaches it to a run's report.
Errors are MSE per pixel, pixels in [0, 1].
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """{target: {"tem": {method: {budget: mean K-step}}, "oh_finetuned": {budget: ...},
    "oh_source_after": {budget: one-step}, "references": {...}}} from benchmark rows."""
    out: dict[str, Any] = {}
    for r in rows:
        t = out.setdefault(
            r["target"],
            {
                "tem": {},
                "oh_finetuned": {},
                "oh_source_after": {},
                "references": {
                    k: r[k]["mean_kstep"] for k in ("copy_last", "oh_full", "oh_unadapted")
                },
            },
        )
        t["tem"].setdefault(r["method"], {})[str(r["budget"])] = r["tem"]["mean_kstep"]
        if "oh_finetuned" in r:
            t["oh_finetuned"][str(r["budget"])] = r["oh_finetuned"]["mean_kstep"]
            t["oh_source_after"][str(r["budget"])] = r["oh_finetuned"]["source_one_step_after"]
    return out


def plot_curve(rows: list[dict[str, Any]], path: Path) -> Path:
    """One panel per target: TEM heads and Oh fine-tuned against N (log axis; N = 0 at 1)."""
    targets = list(dict.fromkeys(r["target"] for r in rows))
    fig, axes = plt.subplots(
        1, len(targets), figsize=(5 * len(targets), 3.8), dpi=110, squeeze=False
    )
    for ax, env in zip(axes[0], targets, strict=True):
        mine = [r for r in rows if r["target"] == env]
        for name in sorted({r["method"] for r in mine if r["budget"] > 0}):
            dyn = sorted((r for r in mine if r["method"] == name), key=lambda r: r["budget"])
            ax.plot(
                [r["budget"] for r in dyn],
                [r["tem"]["mean_kstep"] for r in dyn],
                "o-",
                label=f"TEM head ({name})",
            )
        oh = {r["budget"]: r["oh_finetuned"] for r in mine if "oh_finetuned" in r}
        if oh:
            xs = sorted(oh)
            ax.plot(xs, [oh[n]["mean_kstep"] for n in xs], "s-", color="k", label="Oh fine-tuned")
            ax.plot(
                xs,
                [oh[n]["source_one_step_after"] for n in xs],
                "s:",
                color="k",
                label="Oh: source 1-step error after",
            )
        for r in mine:
            if r["budget"] == 0:
                ax.scatter([1], [r["tem"]["mean_kstep"]], marker="*", s=80, label=r["method"])
        ref = mine[0]
        for key, style in (("copy_last", "--"), ("oh_full", "-."), ("oh_unadapted", ":")):
            ax.axhline(ref[key]["mean_kstep"], linestyle=style, color="grey", linewidth=1)
            ax.annotate(key, (1, ref[key]["mean_kstep"]), fontsize=7, color="grey")
        ax.set_xscale("log")
        ax.set_xlabel("target transitions N (0 plotted at 1)")
        ax.set_ylabel("mean K-step MSE per pixel")
        ax.set_title(env)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def attach_to_report(run_dir: Path, rows: list[dict[str, Any]]) -> bool:
    """Add the curve to ``run_dir``'s report (report.json key ``data_efficiency`` and a section
    of report.md). Returns False when the run has no report yet."""
    from tem_continual.evaluation.report import write_report

    path = run_dir / "report.json"
    if not path.exists():
        return False
    report = json.loads(path.read_text())
    report["data_efficiency"] = summarise(rows)
    plot_curve(rows, run_dir / "figures" / "data_efficiency.png")
    write_report(report, run_dir)
    return True
