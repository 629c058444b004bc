#!/usr/bin/env bash
# The final tables' sweep: every run from one pinned commit, resumable (run it again to go
# on where it stopped; finished runs are skipped). From the repository root:
#   bash results/final/sweep.sh
# The pinned commit's code runs from a git worktree of it (.snapshots/COMMIT); each step
# is one `python -m rl.experiments` command (populations of 8 in float32, two at a time
# on a 2-core machine; CPO one run per process). float32 because it runs at full speed on
# every x86 CPU, where bfloat16 needs AVX-512 or AMX (results/README.md, "The final
# sweep"). Tables I and III go in blocks of ten seeds, so that a partial sweep holds every
# variant and baseline on the same seeds.
set -u
cd "$(dirname "$0")/../.."
PIN=1187f9cd3ce6905dbe163a264d8c87fb1cffc60f
PY=${PYTHON:-.venv/bin/python}
COMMON=(--pin "$PIN" --out results/final --dtype float32 --workers 2 --no-progress)
# where the sweep stands, in the log at the start and after each step (the checkout's
# code, which only reads the records)
status() { date -u; $PY -m rl.experiments status --out results/final || true; }
status
for SEEDS in 0-9 10-19 20-29; do
  # Table I: the nine variants, 50 episodes each
  $PY -m rl.experiments safety --seeds "$SEEDS" "${COMMON[@]}"
  status
  # Table III: the filter baselines and CPO (SSA+RL's runs are Table I's)
  $PY -m rl.experiments compare --seeds "$SEEDS" "${COMMON[@]}"
  status
  # and CPO with the reference library's constants (OmniSafe's), Table III's main CPO row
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
# 300 episodes, as runs of their own in results/final/table2 (a checkout has no checkpoints
# of another session's runs, so continuing Table I's would recompute their 50 episodes
# anyway, and only on the kind of CPU that computed them)
# in populations of 2, not 8: a run that never reaches the threshold trains 300 episodes of
# 1000 steps, and a session (3 hours, a fresh checkout without checkpoints) must finish
# it or recompute it from episode 0 (results/README.md, "Table II's populations")
$PY -m rl.experiments efficiency --seeds 0-9 --cap 300 "${COMMON[@]}" --members 2 --out results/final/table2
status
