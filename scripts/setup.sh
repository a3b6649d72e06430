#!/usr/bin/env bash
# One-shot set-up: a virtual environment in .venv with PyTorch's CPU build and tcmrl (editable, with the
# dev, minari, ray and wandb extras).
#
# PyTorch comes first, on its own and explicitly the CPU build: a plain `pip install torch` on Linux takes
# the CUDA build (several GB). A wheel that pip's find-links already offer (a local wheel cache) is used when
# there is one; otherwise it comes from PyTorch's CPU index (TORCH_INDEX). Its own requirements (sympy, ...)
# are then resolved from the ordinary index with tcmrl's. For a GPU: TORCH_INDEX=default takes the ordinary
# index's (CUDA) build, or TORCH_INDEX=<PyTorch's index for your CUDA version>.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
TORCH_VERSION=${TORCH_VERSION:-2.13.0}
TORCH_INDEX=${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
pip_q() { .venv/bin/python -m pip install -q --disable-pip-version-check "$@"; }
pip_q --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  if pip_q --no-index --no-deps "torch==$TORCH_VERSION" 2>/dev/null; then
    echo "torch $TORCH_VERSION: a local wheel"
  elif [ "$TORCH_INDEX" = default ]; then
    pip_q --no-deps "torch==$TORCH_VERSION"
  else
    pip_q --no-deps --index-url "$TORCH_INDEX" "torch==$TORCH_VERSION"
  fi
fi
pip_q -e ".[dev,minari,ray,wandb]"
echo "tcmrl installed in .venv ($(.venv/bin/python -c 'import tcmrl, torch; print(tcmrl.__version__, "with torch", torch.__version__)'))"
