#!/usr/bin/env bash
# Creates .venv with everything snakeop needs. Idempotent; safe to re-run.
# torch==2.13.0 goes first: it is the CPU build on this machine's disk, and an
# unpinned torch (pulled in by a dependency) would download a multi-GB CUDA build.
# Every other package is pinned by constraints.txt (the versions results were made with).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null
python -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null \
  || python -m pip install -q torch==2.13.0
python -m pip install -q -c constraints.txt -e ".[onnx,dev,ray]"
