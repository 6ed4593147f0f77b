"""Several seeds of ``source_training.py`` as one table: every figure as mean ± std over seeds.

Each run of ``benchmarks/source_training.py`` ends with one JSON line: its model's and the two
trivial predictors' error at k = 1, 10, 30, 50 and the 50-step mean, on that seed's own test
trajectories. Seeds draw other test trajectories, on which even the mean image moves by about
1 dB, so the ratios to the references of the same seed are what compare across seeds: this
script gives both, per seed and as mean ± sample std.

    python benchmarks/seeds_table.py "pose C=16=run0.json,run1.json,run2.json" \
        "pose C=1=c1-0.json,c1-1.json,c1-2.json"

Each argument is ``LABEL=FILE[,FILE...]`` (a file holds a run's output; its last JSON line is
read). Prints a markdown table, then one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tem_continual.evaluation.multiseed import Spread

STEPS = ("k1", "k10", "k30", "k50")


def last_json_line(path: Path) -> dict:
    """The benchmark's figures: the last line of ``path`` that parses as a JSON object."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise SystemExit(f"seeds_table: cannot read {path}: {exc.strerror}") from None
    for line in reversed(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and "source" in record and "ratios" in record:
            return record
    raise SystemExit(f"seeds_table: {path} holds no source_training JSON line")


def summarise(runs: list[dict]) -> dict:
    """Mean ± std over the runs of every error, PSNR and ratio the JSON lines carry."""
    out: dict = {"seeds": [r.get("seed") for r in runs]}
    for k in STEPS:
        out[k] = {
            "mse": Spread.of([r["source"][k]["mse"] for r in runs]),
            "psnr": Spread.of([r["source"][k]["psnr"] for r in runs]),
        }
    out["mean_kstep"] = Spread.of([r["source"]["mean_kstep"] for r in runs])
    for ref in ("mean_image", "copy_last"):
        out[f"over_{ref}"] = Spread.of([r["ratios"][ref]["mean_kstep"] for r in runs])
        out[f"{ref}_k10_ratio"] = Spread.of([r["ratios"][ref]["k10"] for r in runs])
    out["train_s"] = [r.get("tem_source_s") or r.get("oh_source_s") for r in runs]
    return out


def row(label: str, s: dict) -> str:
    cells = [f"{s[k]['psnr'].text('.1f')} dB ({s[k]['mse'].text('.4f')})" for k in STEPS]
    return (
        f"| {label} | {len(s['seeds'])} | "
        + " | ".join(cells)
        + f" | {s['mean_kstep'].text('.4f')} | **{s['over_mean_image'].text('.2f')}** "
        f"({', '.join(f'{v:.2f}' for v in s['over_mean_image'].per_seed)}) | "
        f"{s['over_copy_last'].text('.2f')} |"
    )


def as_json(s: dict) -> dict:
    return {
        key: (
            {"mean": round(v.mean, 5), "std": round(v.std, 5), "per_seed": v.per_seed}
            if isinstance(v, Spread)
            else {m: {"mean": round(x.mean, 5), "std": round(x.std, 5)} for m, x in v.items()}
            if isinstance(v, dict)
            else v
        )
        for key, v in s.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("groups", nargs="+", help="LABEL=FILE[,FILE...]")
    args = ap.parse_args()
    summaries = {}
    for group in args.groups:
        label, sep, files = group.rpartition("=")
        if not sep or not label or not files:
            ap.error(f"expected LABEL=FILE[,FILE...], got {group!r}")
        summaries[label] = summarise([last_json_line(Path(f)) for f in files.split(",") if f])
    print(
        "| configuration | seeds | k = 1: PSNR (MSE) | k = 10 | k = 30 | k = 50 | mean MSE "
        "| mean / mean image (per seed) | mean / copy-last |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for label, s in summaries.items():
        print(row(label, s))
    sys.stdout.flush()
    print(json.dumps({"benchmark": "seeds_table", **{k: as_json(s) for k, s in summaries.items()}}))


if __name__ == "__main__":
    main()
