#!/usr/bin/env bash
# Create .venv (if missing) and install occtens into it, torch==2.13.0 first so that pip never
# pulls a multi-GB CUDA build for the bare torch requirement. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip >/dev/null
if ! python -c "import torch" >/dev/null 2>&1; then
  python -m pip install --quiet "torch==${OCCTENS_TORCH_VERSION:-2.13.0}"
fi
python -m pip install --quiet -e ".[test${OCCTENS_EXTRAS:+,$OCCTENS_EXTRAS}]"
