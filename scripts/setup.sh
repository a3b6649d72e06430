#!/usr/bin/env bash
# One-shot set-up: a virtual environment in .venv with the CPU build of PyTorch and tcmrl.
# torch==2.13.0 is installed first, on its own, so that no dependency resolution pulls a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[dev,minari,ray]"
echo "tcmrl installed in .venv ($(.venv/bin/python -c 'import tcmrl; print(tcmrl.__version__)'))"
