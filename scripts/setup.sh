#!/usr/bin/env bash
# Set up a virtual environment in .venv with tdcr_torch and its test dependencies.
#
# Torch: if the venv (which sees system site-packages) already imports torch, that torch is kept,
# so a GPU user's CUDA build is used as is. Otherwise the CPU build is installed first
# (TDCR_TORCH_SPEC, default torch==2.13.0) so that the bare `torch` requirement below does not
# pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv --system-site-packages .venv
fi
VPY=.venv/bin/python
if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
  echo "setup: no torch found; installing the CPU build (${TDCR_TORCH_SPEC:-torch==2.13.0})"
  "$VPY" -m pip install -q "${TDCR_TORCH_SPEC:-torch==2.13.0}"
fi
"$VPY" -m pip install -q -e ".[dev]"
"$VPY" -c "import torch, tdcr_torch; print(f'setup: tdcr_torch {tdcr_torch.__version__}, torch {torch.__version__}')"
