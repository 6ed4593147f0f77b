#!/usr/bin/env bash
# The main job: set up .venv if needed, draw the environment family, then run continual
# prediction (Algorithm 2) on protocols/quick.yaml into ./store and runs/quick/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p runs/quick
.venv/bin/tem-continual envs show protocols/quick.yaml --out runs/quick/family.png
.venv/bin/tem-continual run protocols/quick.yaml "$@"
.venv/bin/tem-continual ls
