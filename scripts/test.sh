#!/usr/bin/env bash
# The README's test command: sets up .venv (if needed) and runs the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. .venv/bin/activate
export MPLBACKEND=Agg OMP_NUM_THREADS=1
lint-imports  # the layer contracts of pyproject.toml ([tool.importlinter])
python -m pytest "$@"
