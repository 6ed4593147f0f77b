#!/usr/bin/env bash
# The main job: set up .venv if needed, draw the environment family, then run continual
# prediction (Algorithm 2) on protocols/quick-family-pose.yaml (a pose core trained over a family
# of random looks, zero-shot heads) into ./store and runs/quick-family-pose/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p runs/quick-family-pose
.venv/bin/tem-continual envs show protocols/quick-family-pose.yaml --out runs/quick-family-pose/family.png
.venv/bin/tem-continual run protocols/quick-family-pose.yaml "$@"
.venv/bin/tem-continual ls
