"""TEM of several family.py runs on the same new looks, side by side: per look and in all.

Each ``LABEL=DIR`` is a ``benchmarks/family.py --out`` folder (its ``rows.json``, or such a
file itself), read at one
cell (``--cell M16-s0``). The runs must have scored the same looks on the same test trajectories
with the same references (copy-last, the unadapted Oh model, oh_full): a look whose references
differ between runs stops the comparison with its name, so a ratio is never taken against
another look's yardstick. The first run's references are the ones shown.

Prints, per run: TEM / copy-last and / oh_full (mean over the new looks, the bar's counts),
one step / oh_full, latent (and a keyed core's key) alignment and retrieval, the source error;
per look, each run's TEM / oh_full; writes ``--plot`` (error per step, mean over the new looks:
each run's TEM beside copy-last, the unadapted Oh model and oh_full) and ends with one JSON line.
``--over M16-s0,M16-s1,M16-s2`` adds every figure over those cells (mean ± std; counts summed).

    python benchmarks/compare_rows.py plain=docs/figures/family-pose-30 \\
        edges=/root/tem-runs/edges/M16-L128 --cell M16-s0 --plot curves.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from tem_continual.evaluation.plots import save_figure

#: issue 12's bar on a new look: TEM at most this many times oh_full's
OH_FULL_BAR = 1.25
#: what every run must share on a look (the same test trajectories and the same yardsticks)
REFERENCES = ("copy_last", "oh_unadapted", "oh_full")


def read_cell(spec: str, cell: str) -> tuple[str, dict[str, Any]]:
    label, sep, folder = spec.partition("=")
    if not sep or not label or not folder:
        raise SystemExit(f"{spec!r}: give a run as LABEL=DIR")
    try:
        path = Path(folder)
        path = path if path.is_file() else path / "rows.json"  # a rows file, or the run's folder
        if not path.is_file():
            raise SystemExit(f"{label}: no rows.json in {folder}")
        rows = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # unreadable, not JSON, or not a path at all
        raise SystemExit(f"{label}: cannot read the rows of {folder!r}: {exc}") from None
    if not isinstance(rows, dict) or not isinstance(rows.get(cell), dict):
        kept = sorted(rows) if isinstance(rows, dict) else []
        raise SystemExit(f"{label}: {path} has no cell {cell!r} (it has {kept})")
    return label, rows[cell]


def new_looks(cell: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {n: e for n, e in cell["envs"].items() if not e.get("seen")}


def check_same_looks(runs: dict[str, dict[str, Any]]) -> list[str]:
    """The looks every run scored, each with equal references in all of them."""
    (first, cell), *rest = runs.items()
    names = list(new_looks(cell))
    for label, other in rest:
        theirs = new_looks(other)
        if sorted(theirs) != sorted(names):
            raise SystemExit(f"{label}: scored looks {sorted(theirs)}, {first} {sorted(names)}")
        for n in names:
            for k in REFERENCES:
                a, b = cell["envs"][n].get(k), theirs[n].get(k)
                if a is None or b is None or not np.isclose(a, b, rtol=1e-9, atol=0.0):
                    raise SystemExit(f"{label}: {n}'s {k} is {b}, {first}'s {a}: other yardsticks")
    return names


def figures(cell: dict[str, Any], names: list[str]) -> dict[str, float]:
    envs = [cell["envs"][n] for n in names]
    to_full = [e["tem"] / e["oh_full"] for e in envs]
    out = {
        "to_copy_last": float(np.mean([e["tem"] / e["copy_last"] for e in envs])),
        "below_copy_last": int(sum(e["tem"] < e["copy_last"] for e in envs)),
        "to_oh_full": float(np.mean(to_full)),
        "within_oh_full": int(sum(r <= OH_FULL_BAR for r in to_full)),
        "one_step_to_oh_full": float(
            np.mean([e["tem_one_step"] / e["oh_full_one_step"] for e in envs])
        ),
        "alignment": float(np.mean([e["latent"] for e in envs])),
        "retrieval": float(np.mean([e["retrieval"] for e in envs])),
        "source": float(cell["source"]),
        "looks": len(envs),
    }
    if all("key_alignment" in e for e in envs):
        out["key_alignment"] = float(np.mean([e["key_alignment"] for e in envs]))
        out["key_retrieval"] = float(np.mean([e["key_retrieval"] for e in envs]))
    return out


def plot(runs: dict[str, dict[str, Any]], names: list[str], cell: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    first = next(iter(runs.values()))

    def curve(c: dict[str, Any], key: str) -> np.ndarray:
        return np.mean([c["envs"][n]["kstep"][key] for n in names], axis=0)

    for key, style in (("copy_last", ":"), ("oh_unadapted", "-."), ("oh_full", "--")):
        y = curve(first, key)
        ax.plot(np.arange(1, len(y) + 1), y, style, color="grey", label=key.replace("_", " "))
    for label, c in runs.items():
        y = curve(c, "tem")
        ax.plot(np.arange(1, len(y) + 1), y, label=f"TEM ({label})")
    ax.set_xlabel("step k")
    ax.set_ylabel(f"MSE, mean over {len(names)} new looks")
    ax.set_title(f"{cell}: error per step on looks nobody trained on")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


#: the figures that are counts of looks: summed over cells, not averaged
COUNTS = ("below_copy_last", "within_oh_full", "looks")


def over_cells(specs: list[str], cells: list[str]) -> dict[str, dict[str, Any]]:
    """Per run, each figure over ``cells`` (seeds, say; every one checked as one cell is): the
    mean ± std over cells of the ratios, the sums of the counts."""
    per: dict[str, list[dict[str, float]]] = {}
    for cell in cells:
        runs = dict(read_cell(s, cell) for s in specs)
        names = check_same_looks(runs)
        for label, c in runs.items():
            per.setdefault(label, []).append(figures(c, names))
    out: dict[str, dict[str, Any]] = {}
    for label, rows in per.items():
        out[label] = {}
        for k in rows[0]:
            values = [r[k] for r in rows if k in r]
            if k in COUNTS:
                out[label][k] = int(sum(values))
            else:
                std = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
                out[label][k] = {"mean": float(np.mean(values)), "std": std, "n": len(values)}
        shown = ", ".join(
            f"{k} {v}" if k in COUNTS else f"{k} {v['mean']:.3f} ± {v['std']:.3f}"
            for k, v in out[label].items()
        )
        print(f"{label} over {','.join(cells)}: {shown}")
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="LABEL=DIR, a family.py --out folder or its rows file")
    ap.add_argument("--cell", default="M16-s0", help="the rows.json cell (M and seed)")
    ap.add_argument("--plot", default=None, help="write the error-per-step figure here")
    ap.add_argument(
        "--over", default=None,
        help="also these cells (M16-s0,M16-s1,...): each figure's mean ± std over them, the "
        "counts summed",
    )  # fmt: skip
    args = ap.parse_args(argv)
    runs = dict(read_cell(s, args.cell) for s in args.runs)
    if len(runs) != len(args.runs):
        raise SystemExit("give each run its own label")
    names = check_same_looks(runs)
    result = {label: figures(c, names) for label, c in runs.items()}
    for label, f in result.items():
        keys = (
            f"; keys {f['key_alignment']:.2f}, {100 * f['key_retrieval']:.0f} %"
            if "key_alignment" in f
            else ""
        )
        print(
            f"{label}: TEM / copy-last {f['to_copy_last']:.2f} (below on {f['below_copy_last']} "
            f"of {f['looks']}), / oh_full {f['to_oh_full']:.2f} (within {OH_FULL_BAR}x on "
            f"{f['within_oh_full']}), one step / oh_full {f['one_step_to_oh_full']:.2f}; "
            f"alignment {f['alignment']:.2f}, {100 * f['retrieval']:.0f} %{keys}; "
            f"source {f['source']:.5f}"
        )
    print("look       " + " ".join(f"{label:>10}" for label in runs) + "   (TEM / oh_full)")
    per_look = {}
    for n in names:
        ratios = {label: c["envs"][n]["tem"] / c["envs"][n]["oh_full"] for label, c in runs.items()}
        per_look[n] = ratios
        print(f"{n:<10} " + " ".join(f"{r:>10.2f}" for r in ratios.values()))
    if args.plot:
        plot(runs, names, args.cell, Path(args.plot))
    line = {"benchmark": "compare_rows", "cell": args.cell, "runs": result, "per_look": per_look}
    if args.over:
        line["over"] = over_cells(args.runs, args.over.split(","))
    print(json.dumps(line))
    return line


if __name__ == "__main__":
    main()
