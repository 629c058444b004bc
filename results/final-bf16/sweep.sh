#!/usr/bin/env bash
# The bfloat16 sweep: the final tables' runs at the fused trainer's commit 66247b0, for
# CPUs where torch has oneDNN bfloat16 (x86 with AVX-512 or AMX), where it runs about three
# times as fast as the float32 sweep (results/final/sweep.sh); results/sweep.sh picks
# the one that suits the machine. Resumable (run it again to go on where it stopped;
# finished runs are skipped). From the repository root:
#   bash results/final-bf16/sweep.sh
# A bfloat16 run recomputes bit for bit only on the kind of CPU it was computed on, and a
# new checkout has no checkpoints, so a partial run left by another kind of machine cannot
# be continued: move its records aside first (results/README.md, "The final sweep").
set -u
cd "$(dirname "$0")/../.."
PIN=66247b07764e7cd8ca456e21d282706d30a47820
PY=${PYTHON:-.venv/bin/python}
COMMON=(--pin "$PIN" --out results/final-bf16 --dtype bfloat16 --workers 2 --no-progress)
status() { date -u; $PY -m rl.experiments status --out results/final-bf16 || true; }
# 66247b0's headers do not name the machine: each start of the sweep logs it (committed)
$PY -c "import json, time; from rl.book import machine; print(json.dumps({'started': \
time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime()), **machine()}))" >> results/final-bf16/machines.log
status
for SEEDS in 0-9 10-19 20-29; do
  # Table I: the nine variants, 50 episodes each
  $PY -m rl.experiments safety --seeds "$SEEDS" "${COMMON[@]}"
  status
done
for SEEDS in 0-9 10-19 20-29; do
  # Table III: the filter baselines and CPO (SSA+RL's runs are Table I's; CPO's are done)
  $PY -m rl.experiments compare --seeds "$SEEDS" "${COMMON[@]}"
  status
  $PY -m rl.experiments compare --variants CPO --cpo-preset omnisafe --seeds "$SEEDS" "${COMMON[@]}"
  status
done
# The ablations of the authors' TD target and target noise; the continuous robot model
$PY -m rl.experiments safety --variants SSA+RL LfD+SSA+RL --bootstrap-terminal --seeds 0-29 "${COMMON[@]}"
status
$PY -m rl.experiments safety --variants SSA+RL LfD+SSA+RL --absolute-target-noise --seeds 0-29 "${COMMON[@]}"
status
$PY -m rl.experiments safety --variants SSA+RL --robot-model continuous --seeds 0-29 "${COMMON[@]}"
status
# Table II, last (the longest step): seeds 0-9 of every variant to the threshold, at most
# 300 episodes, as runs of their own in results/final-bf16/table2 (a checkout has no
# checkpoints of another session's runs, so continuing Table I's would recompute their 50
# episodes anyway, and only on the kind of CPU that computed them)
# in populations of 2, not 8: a run that never reaches the threshold trains 300 episodes of
# 1000 steps, and a session (3 hours, a fresh checkout without checkpoints) must finish
# it or recompute it from episode 0 (results/README.md, "Table II's populations")
$PY -m rl.experiments efficiency --seeds 0-9 --cap 300 "${COMMON[@]}" --members 2 --out results/final-bf16/table2
status
