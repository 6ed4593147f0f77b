#!/usr/bin/env bash
# The main job: set up .venv if needed, draw the environment family, then run continual
# prediction (Algorithm 2) on protocols/quick-family.yaml (a core trained over a family of random
# looks, zero-shot heads) into ./store and runs/quick-family/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p runs/quick-family
.venv/bin/tem-continual envs show protocols/quick-family.yaml --out runs/quick-family/family.png
.venv/bin/tem-continual run protocols/quick-family.yaml "$@"
.venv/bin/tem-continual ls
