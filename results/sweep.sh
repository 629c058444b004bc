#!/usr/bin/env bash
# Go on with the final sweep that suits this machine (from the repository root):
#   bash results/sweep.sh
# Where torch multiplies bfloat16 matrices with oneDNN (x86 with AVX-512 or AMX), the
# bfloat16 sweep (results/final-bf16, pinned at 66247b0) runs about three times as fast as
# the float32 one; elsewhere (x86 with AVX2 only) bfloat16 crawls and the float32 sweep
# (results/final, pinned at 1187f9c) goes on. Each is one pinned commit; whichever is
# complete first gives the final tables (results/README.md, "The final sweep").
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
if $PY -c "import sys; from rl.fused import native_bf16; sys.exit(0 if native_bf16() else 1)"; then
  exec bash results/final-bf16/sweep.sh
else
  exec bash results/final/sweep.sh
fi
