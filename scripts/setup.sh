#!/usr/bin/env bash
# Create or reuse .venv and install tem-continual with its test tools.
# torch==2.13.0 goes first: it is a CPU build on local disk here, and installing it before the
# package keeps pip from pulling a multi-GB CUDA build to satisfy the package's torch range.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
VPY=.venv/bin/python
stamp=.venv/.tem-continual-installed
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$VPY" -c "import tem_continual, torch" 2>/dev/null; then
    exit 0
fi
"$VPY" -m pip install --quiet --upgrade pip
"$VPY" -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null \
    || "$VPY" -m pip install --quiet torch==2.13.0
"$VPY" -m pip install --quiet -e ".[test,postgres,ray]"
echo "$want" > "$stamp"
