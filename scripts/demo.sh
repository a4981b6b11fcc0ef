#!/usr/bin/env bash
# One command for a new user: set up .venv and run the end-to-end demo on the synthetic world.
# Extra arguments go to `occtens demo` (e.g. --out DIR, --quick).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
occtens demo "$@"
