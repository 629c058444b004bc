#!/usr/bin/env bash
# The predictive filter's sweep: Predictive SSA+RL, SSA+RL sensing as far (0.3) and
# LfD+Predictive SSA+RL, Table I's protocol (50 episodes, seeds 0-29), all at one pinned
# commit, in the default precision of the machine (portable float32 on an AVX2-only CPU:
# records that reproduce bit for bit on any x86-64). Resumable: run it again to go on
# where it stopped (finished runs are skipped). From the repository root:
#   bash results/predictive/sweep.sh
set -u
cd "$(dirname "$0")/../.."
PIN=${PIN:-88c324a}
PY=${PYTHON:-.venv/bin/python}
COMMON=(--pin "$PIN" --out results/predictive --workers 2 --no-progress)
status() { date -u; $PY -m rl.experiments status --out results/predictive || true; }
status
for SEEDS in 0-7 8-15 16-23 24-29; do
  $PY -m rl.experiments safety --variants "Predictive SSA+RL" "SSA+RL (range 0.3)" --seeds "$SEEDS" "${COMMON[@]}"
  status
done
$PY -m rl.experiments safety --variants "LfD+Predictive SSA+RL" --seeds 0-29 "${COMMON[@]}"
status
