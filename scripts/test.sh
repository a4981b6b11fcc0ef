#!/usr/bin/env bash
# One command for a new user (and CI): set up .venv and run the fast test suite.
# Extra arguments go to pytest (e.g. `-m slow` for the end-to-end tests, `-m ''` for all).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
python -m pytest -q "$@"
