#!/usr/bin/env bash
# One command for a new user: set up .venv and run the end-to-end demo on the synthetic world.
# Extra arguments go to `occtens demo` (e.g. --out DIR, --quick, --from-scratch, --weights DIR).
# The demo needs no browser: set-up skips chromium here (scripts/test.sh installs it for the tests).
set -euo pipefail
cd "$(dirname "$0")/.."
OCCTENS_BROWSER="${OCCTENS_BROWSER:-0}" bash scripts/setup.sh
. .venv/bin/activate
occtens demo "$@"
