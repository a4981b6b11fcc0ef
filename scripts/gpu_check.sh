#!/usr/bin/env bash
# The GPU check, one command: CUDA tests, CUDA-synchronised forecast latency (fp32 / bf16, batch 1 / 8,
# eager and torch.compile)
# and one paper-preset training step of each stage at batch 1 / 2 / 4 / 8 with peak memory, written as
# gpu_check.json + summary.txt under --out DIR (default $OUT, else ./gpu_check_out). At most 10 minutes
# on one H100 (the measurements stop at --budget-s 540; the whole run is killed at 600 s).
#
#   bash scripts/gpu_check.sh [--out DIR]         # on a GPU machine
#   bash scripts/gpu_check.sh --dry-run           # the same script on the CPU at the tiny preset (slow tests)
#
# Needs nothing but the repository and a Python whose torch sees CUDA: $OCCTENS_PYTHON, else .venv's
# python, else python3, the first whose torch has CUDA (with --dry-run: the first that imports torch).
# Exit codes: 0 all sections ran, 1 a section failed (named in the JSON), 2 no CUDA, 124 time limit.
set -euo pipefail
cd "$(dirname "$0")/.."
dry=0
for a in "$@"; do [ "$a" = "--dry-run" ] && dry=1; done
want='import torch, sys; sys.exit(0 if torch.cuda.is_available() else 3)'
[ "$dry" = 1 ] && want='import torch'
py=""
for cand in "${OCCTENS_PYTHON:-}" .venv/bin/python python3; do
  [ -n "$cand" ] || continue
  command -v "$cand" >/dev/null 2>&1 || [ -x "$cand" ] || continue
  if "$cand" -c "$want" >/dev/null 2>&1; then py=$cand; break; fi
done
if [ -z "$py" ]; then
  if [ "$dry" = 1 ]; then
    echo "gpu_check: no Python with torch found (tried \$OCCTENS_PYTHON, .venv/bin/python, python3); run scripts/setup.sh" >&2
  else
    echo "gpu_check: no Python whose torch sees CUDA (tried \$OCCTENS_PYTHON, .venv/bin/python, python3): not a GPU machine, or a CPU-only torch; --dry-run rehearses on the CPU" >&2
  fi
  exit 2
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
exec timeout --signal=TERM --kill-after=10 "${OCCTENS_GPU_CHECK_TIMEOUT:-600}" "$py" scripts/gpu_check.py "$@"
