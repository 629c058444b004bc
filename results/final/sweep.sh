#!/usr/bin/env bash
# The final tables' sweep: every run from one pinned commit, resumable (run it again to go
# on where it stopped; finished runs are skipped). From the repository root:
#   bash results/final/sweep.sh
# The pinned commit's code runs from a git worktree of it (.snapshots/COMMIT); each step
# is one `python -m rl.experiments` command (populations of 8, bfloat16 hidden layers,
# two at a time on this 2-core machine; CPO one run per process).
set -u
cd "$(dirname "$0")/../.."
PIN=66247b07764e7cd8ca456e21d282706d30a47820
PY=${PYTHON:-.venv/bin/python}
COMMON=(--pin "$PIN" --out results/final --dtype bfloat16 --workers 2 --no-progress)
# Table I: the nine variants, 30 seeds, 50 episodes each
$PY -m rl.experiments safety --seeds 0-29 "${COMMON[@]}"
# Table III: the filter baselines and CPO, 30 seeds (SSA+RL's runs are Table I's)
$PY -m rl.experiments compare --seeds 0-29 "${COMMON[@]}"
# and CPO with the reference library's constants (OmniSafe's), Table III's second CPO row
$PY -m rl.experiments compare --variants CPO --cpo-preset omnisafe --seeds 0-29 "${COMMON[@]}"
# Table II: seeds 0-9 of every variant continue to the threshold, at most 300 episodes
$PY -m rl.experiments efficiency --seeds 0-9 --cap 300 "${COMMON[@]}"
# Ablations of the authors' TD target and target noise; the continuous robot model
$PY -m rl.experiments safety --variants SSA+RL LfD+SSA+RL --bootstrap-terminal --seeds 0-29 "${COMMON[@]}"
$PY -m rl.experiments safety --variants SSA+RL LfD+SSA+RL --absolute-target-noise --seeds 0-29 "${COMMON[@]}"
$PY -m rl.experiments safety --variants SSA+RL --robot-model continuous --seeds 0-29 "${COMMON[@]}"
