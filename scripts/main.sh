#!/usr/bin/env bash
# The main job: set up .venv if needed, draw the environment family, then run continual
# prediction (Algorithm 2) on protocols/quick-family-pose-short.yaml (a pose core trained over a
# family of random looks, zero-shot heads; quick-family-pose.yaml with shorter training, so it
# stays within 5 minutes on 2 cores) into ./store and runs/quick-family-pose-short/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --bare
mkdir -p runs/quick-family-pose-short
.venv/bin/tem-continual envs show protocols/quick-family-pose-short.yaml \
  --out runs/quick-family-pose-short/family.png
.venv/bin/tem-continual run protocols/quick-family-pose-short.yaml "$@"
.venv/bin/tem-continual ls
