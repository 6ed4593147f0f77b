#!/usr/bin/env bash
# The test command: set up .venv if needed, check lint, run the whole suite on 2 workers.
# With TEM_CONTINUAL_TEST_DB_URL set, the store tests also run against that database.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest -n 2 "$@"
