#!/usr/bin/env bash
# Create .venv (if missing) and install occtens into it, torch==2.13.0 first so that pip never
# pulls a multi-GB CUDA build for the bare torch requirement; then make sure a headless chromium is
# there for the report's browser test (the distribution's package, via apt-get when run as root;
# OCCTENS_BROWSER=0 skips this, OCCTENS_CHROMIUM=PATH names a browser of your own). Idempotent;
# the installers' output goes to .venv/setup.log and is shown only if a step fails.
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
if [ "${OCCTENS_BROWSER:-1}" != 0 ] && [ -z "${OCCTENS_CHROMIUM:-}" ]; then
  if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1 \
     && ! command -v google-chrome >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
      echo "setup: installing chromium (apt-get) for the report's browser test"
      # not fatal: without a browser only the report's browser test is skipped
      if ! { apt-get update && env DEBIAN_FRONTEND=noninteractive apt-get install -y chromium; } >>"$log" 2>&1; then
        echo "setup: apt-get could not install chromium (see $log): the report's browser test will be skipped" >&2
      fi
    else
      echo "setup: no chromium found, and it can only be installed here with apt-get as root: the report's" \
           "browser test will be skipped (install chromium, or set OCCTENS_CHROMIUM=/path/to/chrome)" >&2
    fi
  fi
fi
