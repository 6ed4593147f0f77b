"""The continual run's report: ``report.json`` (numbers) and ``report.md`` (pictures + tables).

Everything here is computed from the runner's step records, so a resumed run, whose records
are the same, writes the same report. Errors are MSE per pixel with pixels in [0, 1].
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tem_continual.atomic import write_atomic
from tem_continual.evaluation.continual import bit_identical, forgetting, one_step_matrix
from tem_continual.evaluation.plots import save_figure
from tem_continual.evaluation.records import (
    AdaptationSummary,
    EfficiencyCurve,
    HeadSize,
    Report,
    StepRecord,
    Transfer,
    UnseenLook,
    read_record,
    to_json,
)

METRIC = "mean squared error per pixel, pixels in [0, 1]"
_ALIGN = (
    "latent",
    "latent_chance",
    "retrieval",
    "retrieval_chance",
    "translation",
    "translation_identity",
)


def save_png(image: np.ndarray, path: Path, scale: int = 2) -> Path:
    """Write an RGB uint8 image as PNG, enlarged ``scale`` times (nearest) for legibility."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.asarray(image)
    if scale > 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return path


def build_report(
    protocol_name: str,
    steps: list[StepRecord],
    heads: dict[str, HeadSize],
    core_params: int,
    adaptation: AdaptationSummary,
    unroll: str = "pixel",
    unseen: dict[str, UnseenLook] | None = None,
) -> Report:
    """The report from the step records (one per environment, in sequence order)."""
    envs = [s.env for s in steps]
    last = steps[-1].scored
    m_tem = one_step_matrix(steps, envs, "tem")
    m_oh = one_step_matrix(steps, envs, "finetuned")
    kstep: dict[str, dict[str, list[float]]] = {
        "tem": {},
        "finetuned": {},
        "oh_full": {},
        "oh_unadapted": {},
        "copy_last": {},
    }
    for j, env in enumerate(envs):
        refs = steps[j].scored.references
        kstep["tem"][env] = last.tem[env].kstep
        kstep["finetuned"][env] = last.finetuned[env].kstep
        kstep["oh_full"][env] = refs.oh_full.kstep
        kstep["oh_unadapted"][env] = refs.oh_unadapted.kstep
        kstep["copy_last"][env] = refs.copy_last.kstep
    if all(s.scored.references.mean_image is not None for s in steps):
        kstep["mean_image"] = {s.env: s.scored.references.mean_image.kstep for s in steps}
    seconds: dict[str, float] = {}
    for s in steps:
        for phase, value in s.seconds.items():
            seconds[phase] = round(seconds.get(phase, 0.0) + value, 3)
    transfer = {}
    for env in envs[1:]:
        mean = {k: float(np.mean(kstep[k][env])) for k in kstep}
        transfer[env] = Transfer(
            mean_kstep=mean,
            tem_to_oh_full=mean["tem"] / max(mean["oh_full"], 1e-12),
            tem_to_copy_last=mean["tem"] / max(mean["copy_last"], 1e-12),
            tem_to_oh_unadapted=mean["tem"] / max(mean["oh_unadapted"], 1e-12),
        )
    return Report(
        protocol=protocol_name,
        metric=METRIC,
        envs=envs,
        one_step={"tem": m_tem, "finetuned": m_oh},
        kstep=kstep,
        forgetting={"tem": forgetting(m_tem, envs), "finetuned": forgetting(m_oh, envs)},
        bit_identical={
            "tem": bit_identical(steps, envs, "tem"),
            "finetuned": bit_identical(steps, envs, "finetuned"),
        },
        alignment={s.env: s.alignment for s in steps if s.alignment is not None},
        transfer=transfer,
        adaptation=adaptation,
        heads=heads,
        core_params=core_params,
        seconds=seconds,
        unroll=unroll,
        unseen=unseen or {},
    )


def _plot_kstep(report: Report, env: str, styles: dict, title: str, path: Path) -> Path:
    """K-step curves of ``report.kstep[key][env]``, one line per key of ``styles``."""
    fig, ax = plt.subplots(figsize=(5.6, 3.6), dpi=110)
    for key, style in styles.items():
        values = report.kstep[key][env]
        ax.plot(np.arange(1, len(values) + 1), values, **style)
    ax.set_xlabel("prediction step k")
    ax.set_ylabel("MSE per pixel")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def _plot_transfer(report: Report, env: str, path: Path) -> Path:
    styles = {
        "tem": {"label": "TEM (adapted head)", "linewidth": 2.2},
        "oh_full": {"label": "Oh, trained on the target's D_T", "linewidth": 1.6},
        "oh_unadapted": {"label": "Oh, source model unadapted", "linewidth": 1.4},
        "finetuned": {
            "label": "Oh, fine-tuned along the sequence (end)",
            "linewidth": 1.2,
            "linestyle": ":",
        },
        "copy_last": {"label": "copy last frame", "linestyle": "--", "color": "grey"},
    }
    return _plot_kstep(report, env, styles, f"{env}: K-step error (Fig. 9)", path)


def source_below(report: Report) -> dict[str, tuple[int, float]] | None:
    """Per reference (copy-last, the mean image): at how many of the source's K steps TEM is
    below it, and its worst step ratio; None for a report without the mean image."""
    if "mean_image" not in report.kstep:
        return None
    env = report.envs[0]
    tem = np.asarray(report.kstep["tem"][env])
    out = {}
    for ref in ("copy_last", "mean_image"):
        ratio = tem / np.maximum(np.asarray(report.kstep[ref][env]), 1e-12)
        out[ref] = (int((ratio < 1).sum()), float(ratio.max()))
    return out


def _source_lines(report: Report, figs: Path) -> list[str]:
    """The source's K-step curve against the trivial predictors: a core that does not beat
    the mean image there cannot be carried anywhere."""
    below = source_below(report)
    if below is None:
        return []
    env = report.envs[0]
    styles = {
        "tem": {"label": "TEM", "linewidth": 2.2},
        "oh_full": {"label": "Oh, trained on the source", "linewidth": 1.6},
        "copy_last": {"label": "copy last frame", "linestyle": "--", "color": "grey"},
        "mean_image": {"label": "mean D_T image", "linestyle": "-.", "color": "tab:purple"},
    }
    title = f"{env}: K-step error of the core's own look"
    _plot_kstep(report, env, styles, title, figs / f"source-{env}.png")
    k = len(report.kstep["tem"][env])
    mean = {m: float(np.mean(report.kstep[m][env])) for m in styles}
    (n_copy, w_copy), (n_mean, w_mean) = below["copy_last"], below["mean_image"]
    return [
        f"## The source ({env})",
        "",
        f"![source](figures/source-{env}.png)",
        "",
        f"Mean K-step error: TEM {mean['tem']:.5f}, Oh {mean['oh_full']:.5f}, copy last "
        f"{mean['copy_last']:.5f}, mean D_T image {mean['mean_image']:.5f}. TEM is below "
        f"copy-last at {n_copy} of {k} steps (worst step ratio {w_copy:.2f}) and below the mean "
        f"image at {n_mean} of {k} (worst {w_mean:.2f}).",
        "",
    ]


def _plot_continual(report: Report, path: Path) -> Path:
    envs = report.envs
    fig, axes = plt.subplots(1, 2, figsize=(9.6, 3.6), dpi=110, sharey=True)
    for ax, key, title in zip(axes, ("tem", "finetuned"), ("TEM", "Oh fine-tuned"), strict=True):
        m = report.one_step[key]
        for j, env in enumerate(envs):
            xs = [i for i in range(len(m)) if m[i][j] is not None]
            ax.plot(xs, [m[i][j] for i in xs], marker="o", label=env)
        ax.set_xticks(range(len(envs)), [f"after\n{e}" for e in envs], fontsize=7)
        ax.set_title(f"{title}: one-step error on each environment (Fig. 11)", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("one-step MSE per pixel")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def _fmt(v: Any) -> str:
    return "—" if v is None else f"{v:.5f}"


def _efficiency_lines(curve: dict[str, EfficiencyCurve] | None, figs: Path) -> list[str]:
    """The data-efficiency section, present once ``benchmarks/adaptation.py --run`` has run."""
    if not curve:
        return []
    lines = [
        "## Data efficiency",
        "",
        "Mean K-step error on each target against the number of target transitions N the head "
        "(or the fine-tuned Oh model) saw; from `benchmarks/adaptation.py --run`. The Oh row "
        "'source after' is its one-step error on the source afterwards (forgetting); TEM's "
        "source predictions cannot change.",
        "",
    ]
    if (figs / "data_efficiency.png").exists():
        lines += ["![data efficiency](figures/data_efficiency.png)", ""]
    for env, c in curve.items():
        budgets = sorted(
            {int(b) for m in c.tem.values() for b in m} | {int(b) for b in c.oh_finetuned}
        )
        lines += [
            f"### {env}",
            "",
            "| model | " + " | ".join(f"N={b}" for b in budgets) + " |",
            "|---" * (len(budgets) + 1) + "|",
        ]
        rows = [(f"TEM {m}", v) for m, v in sorted(c.tem.items())]
        rows += [("Oh fine-tuned", c.oh_finetuned), ("Oh: source after", c.oh_source_after)]
        for name, vals in rows:
            cells = [_fmt(vals.get(str(b))) for b in budgets]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        refs = c.references
        lines += [
            "",
            f"References: copy-last {refs['copy_last']:.5f}, oh_full {refs['oh_full']:.5f}, "
            f"oh_unadapted {refs['oh_unadapted']:.5f}.",
            "",
        ]
    return lines


def _unseen_lines(report: Report) -> list[str]:
    """The table of looks nobody trained on (claim C2 as a distribution, not three points)."""
    if not report.unseen:
        return []
    rows = report.unseen.values()
    below_copy = sum(u.tem_to_copy_last < 1 for u in rows)
    below_oh = sum(u.tem_to_oh_unadapted < 1 for u in rows)
    full = all(u.tem_to_oh_full is not None for u in rows)
    within = sum(u.tem_to_oh_full is not None and u.tem_to_oh_full <= 1.25 for u in rows)
    lines = [
        "## Looks nobody trained on (evaluation.unseen_looks)",
        "",
        f"Each look's head comes from its first observation alone. TEM is below copy-last on "
        f"{below_copy} of {len(rows)} and below the unadapted baseline on {below_oh} of "
        f"{len(rows)}"
        + (
            f"; within 1.25x of Oh trained from scratch on the look on {within} of {len(rows)}."
            if full
            else "."
        ),
        "",
        "| look | light | method | TEM | copy last | Oh unadapted | "
        + ("Oh from scratch | " if full else "")
        + "TEM / copy last | TEM / Oh unadapted |"
        + (" TEM / Oh from scratch |" if full else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|---|" if full else ""),
    ]
    for env, u in report.unseen.items():
        m = u.mean_kstep
        lines.append(
            f"| {env} | {u.appearance.get('light')} | {u.method} | {m['tem']:.5f} | "
            f"{m['copy_last']:.5f} | {m['oh_unadapted']:.5f} | "
            + (f"{m['oh_full']:.5f} | " if full else "")
            + f"{u.tem_to_copy_last:.2f} | {u.tem_to_oh_unadapted:.2f} |"
            + (f" {u.tem_to_oh_full:.2f} |" if full else "")
        )
    return [*lines, ""]


def write_report(report: Report, out: Path) -> tuple[Path, Path]:
    """Write report.json and report.md (with its figures) into ``out``."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "report.json"
    write_atomic(json_path, (json.dumps(to_json(report), indent=1, sort_keys=True) + "\n").encode())
    figs = out / "figures"
    envs = report.envs
    through = "pixels (the paper's)" if report.unroll == "pixel" else "latent space"
    lines = [
        f"# Continual prediction: protocol `{report.protocol}`",
        "",
        f"Errors are {METRIC}. TEM's K-step unroll goes through {through}.",
        "",
    ]
    _plot_continual(report, figs / "continual.png")
    lines += ["## Continual prediction (Fig. 11)", "", "![continual](figures/continual.png)", ""]
    lines += _source_lines(report, figs)
    for key, title in (("tem", "TEM"), ("finetuned", "Oh fine-tuned")):
        lines += [
            f"One-step error, {title} (row: after step; column: environment)",
            "",
            "| after | " + " | ".join(envs) + " |",
            "|---" * (len(envs) + 1) + "|",
        ]
        for i, row in enumerate(report.one_step[key]):
            lines.append(f"| {envs[i]} | " + " | ".join(_fmt(v) for v in row) + " |")
        lines.append("")
    lines += [
        "## Forgetting",
        "",
        "Error after the last step minus error right after learning the environment "
        "(one-step; positive = worse).",
        "",
        "| environment | TEM | TEM bit-identical | Oh fine-tuned |",
        "|---|---|---|---|",
    ]
    for env in envs:
        f_tem, f_oh = report.forgetting["tem"][env], report.forgetting["finetuned"][env]
        same = report.bit_identical["tem"][env]
        lines.append(f"| {env} | {f_tem:+.6f} | {same} | {f_oh:+.6f} |")
    ad = report.adaptation
    lines += [
        "",
        "## Transfer to the targets (Fig. 9)",
        "",
        f"Adaptation: method `{ad.method}` (head: {ad.head}), "
        f"{ad.target_observations} target observation(s), "
        f"{ad.transitions} target transition(s).",
        "",
    ]
    if len(envs) > 1:
        lines += [
            "| target | TEM | Oh full | Oh unadapted | copy last | TEM / Oh full | "
            "latent alignment (chance) | retrieval (chance) | translation (identity) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
    for env in envs[1:]:
        t = report.transfer[env]
        m = t.mean_kstep
        found = report.alignment.get(env)
        a = {k: float("nan") for k in _ALIGN} | (to_json(found) if found else {})
        lines.append(
            f"| {env} | {m['tem']:.5f} | {m['oh_full']:.5f} | {m['oh_unadapted']:.5f} | "
            f"{m['copy_last']:.5f} | {t.tem_to_oh_full:.2f} | "
            f"{a['latent']:.3f} ({a['latent_chance']:.3f}) | "
            f"{a['retrieval']:.3f} ({a['retrieval_chance']:.3f}) | "
            f"{a['translation']:.4f} ({a['translation_identity']:.4f}) |"
        )
    lines.append("")
    for env in envs[1:]:
        _plot_transfer(report, env, figs / f"transfer-{env}.png")
        lines += [f"### {env}", "", f"![transfer {env}](figures/transfer-{env}.png)", ""]
        if (figs / f"alignment-{env}.png").exists():
            lines += [
                "Rows: target frame y, its translation G_X(F_Y(y)), the pose-paired source "
                "frame x.",
                "",
                f"![alignment {env}](figures/alignment-{env}.png)",
                "",
            ]
    lines += _unseen_lines(report)
    lines += ["## Predicted trajectories (Fig. 10)", ""]
    for env in envs:
        if (figs / f"trajectories-{env}.png").exists():
            lines += [
                f"### {env}",
                "",
                f"![trajectories {env}](figures/trajectories-{env}.png)",
                "",
            ]
    lines += _efficiency_lines(report.data_efficiency, figs)
    lines += [
        "## Sizes and time",
        "",
        f"Core parameters: {report.core_params}",
        "",
        "| environment | head version | head parameters |",
        "|---|---|---|",
    ]
    for env, h in report.heads.items():
        lines.append(f"| {env} | {h.version} | {h.params} |")
    lines += ["", "| phase | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in sorted(report.seconds.items())]
    md_path = out / "report.md"
    write_atomic(md_path, ("\n".join(lines) + "\n").encode())
    return json_path, md_path


def read_report(path: Path) -> Report:
    """A run's report.json, validated (for the CLI summary, benchmarks, re-rendering)."""
    return read_record(Report, path)
