#!/usr/bin/env bash
# Create .venv (if missing) and install occtens into it, torch==2.13.0 first so that pip never
# pulls a multi-GB CUDA build for the bare torch requirement. Idempotent; pip's output goes to
# .venv/setup.log and is shown only if a step fails.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$PY" --version 2>&1)"
  "$PY" -m venv .venv
fi
. .venv/bin/activate
log=.venv/setup.log
: >"$log"
step() {
  if ! "$@" >>"$log" 2>&1; then
    echo "setup: failed: $*" >&2
    tail -n 40 "$log" >&2
    exit 1
  fi
}
step python -m pip install --upgrade pip
if ! python -c "import torch" >/dev/null 2>&1; then
  echo "setup: installing torch==${OCCTENS_TORCH_VERSION:-2.13.0}"
  step python -m pip install "torch==${OCCTENS_TORCH_VERSION:-2.13.0}"
fi
step python -m pip install -e ".[test${OCCTENS_EXTRAS:+,$OCCTENS_EXTRAS}]"
echo "setup: .venv ready (occtens $(python -c 'import occtens; print(occtens.__version__)'), torch $(python -c 'import torch; print(torch.__version__)'))"
