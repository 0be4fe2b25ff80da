#!/usr/bin/env bash
# Create models/.venv with torch, shap, onnx, onnxruntime, onnxscript, numpy (see
# requirements.txt). Idempotent; the venv is gitignored. torch from PyPI pulls CUDA
# packages (~6 GB); to use a CPU-only wheel index instead, set TORCH_INDEX_URL.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
PIP=.venv/bin/pip
$PIP install --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  if [ -n "${TORCH_INDEX_URL:-}" ] && $PIP install --timeout 20 torch --index-url "$TORCH_INDEX_URL"; then
    :
  else
    $PIP install torch
  fi
fi
$PIP install -r requirements.txt
