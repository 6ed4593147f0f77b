#!/usr/bin/env bash
# Create or reuse .venv and install tem-continual: `setup.sh` with its test, postgres and ray
# extras (the test command's), `setup.sh --bare` the package alone (the main job's, which needs
# none of them: about 15 s less on a fresh machine). A bare .venv gets the extras when the full
# set-up runs later; a full one serves --bare as it is.
# torch==2.13.0 goes first: it is a CPU build on local disk here, and installing it before the
# package keeps pip from pulling a multi-GB CUDA build to satisfy the package's torch range.
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in
    "") level=full; target=".[test,postgres,ray]" ;;
    --bare) level=bare; target="." ;;
    *) echo "setup.sh: unknown option '$1' (expected nothing or --bare)" >&2; exit 2 ;;
esac
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
VPY=.venv/bin/python
stamp=.venv/.tem-continual-installed
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
have=$(cat "$stamp" 2>/dev/null || true)
if { [ "$have" = "$want full" ] || [ "$have" = "$want $level" ]; } \
    && "$VPY" -c "import tem_continual, torch" 2>/dev/null; then
    exit 0
fi
"$VPY" -m pip install --quiet --upgrade pip
"$VPY" -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null \
    || "$VPY" -m pip install --quiet torch==2.13.0
"$VPY" -m pip install --quiet -e "$target"
echo "$want $level" > "$stamp"
