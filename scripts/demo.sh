#!/usr/bin/env bash
# The README's main job: set up .venv (if needed) and run the demo pipeline.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. .venv/bin/activate
export MPLBACKEND=Agg
snakeop demo "$@"
