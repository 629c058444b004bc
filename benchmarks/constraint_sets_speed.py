"""The cost of constraint sets: the paper's filter before and after them, and with a box.

Two questions, each answered by timing in alternating child processes of one run (the
same machine state for both sides, one core each):

1. Does the paper's case (SSA on the distance index, 3 obstacles of 8 slots, the problems
   of ``filter_speed.py``) cost what it did before filters took several indices? The
   code of :data:`BASELINE` (the last commit before them) is exported with ``git archive``
   into a temporary folder and timed beside the working tree.
2. What does a 6-row state index add? The paper's index plus a box on
   ``(p_x, p_y, v_x)`` (position rows of relative degree two, lifted with k = 2), on the
   same problems, compiled: single calls and ``batch``.

Medians over ``--rounds`` rounds (each a median over the problems).

    python benchmarks/constraint_sets_speed.py [--problems 2000] [--rounds 5] [--baseline COMMIT]

``--baseline`` times another commit's code in place of :data:`BASELINE` (any commit whose
``safefilter`` builds the paper's SSA: the one before a change, to see what it cost).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "ebe0784"
"""The commit before filters took several indices (state indices, lifts)."""


def child(problems: int, with_box: bool) -> dict[str, float]:
    """Time the compiled paper SSA (and, with ``with_box``, SSA with the box) here."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from filter_speed import SLOTS, make_problems

    ssa, probs = make_problems(problems)
    out = {"paper_single": _single(ssa.compile(max_obstacles=SLOTS), probs)}
    out["paper_batch"] = _batch(ssa.compile(max_obstacles=SLOTS), probs, SLOTS)
    if with_box:
        import casadi as ca

        from safefilter import SSA, StateIndex

        x = ssa.system.state
        box = StateIndex.box(
            ssa.system, ca.vertcat(x[0], x[1], x[2]), [-1, -1, -0.015], [1, 1, 0.015],
            lift=[2.0, 2.0, None, 2.0, 2.0, None], name="box",
        )  # fmt: skip
        both = SSA([ssa.index, box], eta=0.5).compile(max_obstacles=SLOTS)
        out["box_single"] = _single(both, probs)
        out["box_batch"] = _batch(both, probs, SLOTS)
    return out


def _single(fast, probs) -> float:  # type: ignore[no-untyped-def]
    for p in probs[:50]:
        fast(*p)
    times = np.empty(len(probs))
    for i, (x, obs, u_ref) in enumerate(probs):
        t = time.perf_counter_ns()
        fast(x, obs, u_ref)
        times[i] = time.perf_counter_ns() - t
    return float(np.median(times)) / 1e3


def _batch(fast, probs, slots: int, repeats: int = 20) -> float:  # type: ignore[no-untyped-def]
    from filter_speed import batch_arrays

    xs, obs, mask, us = batch_arrays(probs, slots)
    fast.batch(xs, obs, mask, us)
    per = []
    for _ in range(repeats):
        t = time.perf_counter_ns()
        fast.batch(xs, obs, mask, us)
        per.append((time.perf_counter_ns() - t) / 1e3 / len(probs))
    return float(np.median(per))


def _run_child(code_root: Path, problems: int, with_box: bool) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(code_root))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(problems)]
    if with_box:
        cmd.append("--with-box")
    out = subprocess.run(cmd, env=env, cwd=code_root, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


def export_baseline(dest: Path) -> bool:
    """``git archive`` of :data:`BASELINE` into ``dest``; False where git or it is missing."""
    try:
        archive = subprocess.run(
            ["git", "archive", BASELINE, "safefilter", "benchmarks/filter_speed.py"],
            cwd=ROOT, capture_output=True, check=True,
        )  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return False
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return True


def main(problems: int = 2000, rounds: int = 5) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        have_base = export_baseline(base)
        now, before = [], []
        for _ in range(rounds):  # alternate, so both sides see the same machine
            now.append(_run_child(ROOT, problems, True))
            if have_base:
                before.append(_run_child(base, problems, False))
    med = {k: float(np.median([r[k] for r in now])) for k in now[0]}
    print(f"compiled SSA, 3 active obstacles of 8 slots, {problems} problems, {rounds} rounds\n")
    print("| filter | single call, median us | batched, us per problem |")
    print("| --- | ---: | ---: |")
    if before:
        b = {k: float(np.median([r[k] for r in before])) for k in before[0]}
        med.update({f"baseline_{k}": v for k, v in b.items()})
        print(
            f"| paper's SSA at {BASELINE} (before) | {b['paper_single']:.2f} | "
            f"{b['paper_batch']:.3f} |"
        )
    print(f"| paper's SSA now | {med['paper_single']:.2f} | {med['paper_batch']:.3f} |")
    print(f"| paper's SSA + 6-row box now | {med['box_single']:.2f} | {med['box_batch']:.3f} |")
    if before:
        ratio_s = med["paper_single"] / med["baseline_paper_single"]
        ratio_b = med["paper_batch"] / med["baseline_paper_batch"]
        print(f"\nnow / before, paper's case: single {ratio_s:.3f}, batched {ratio_b:.3f}")
    else:
        print(f"\n(no baseline: git or commit {BASELINE} is not available here)")
    return med


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        print(json.dumps(child(int(sys.argv[2]), "--with-box" in sys.argv)))
        raise SystemExit(0)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--baseline", default=BASELINE, help=f"the commit to compare (default {BASELINE})"
    )
    a = parser.parse_args()
    BASELINE = a.baseline
    if a.problems < 1 or a.rounds < 1:
        parser.error("--problems and --rounds must be positive")
    main(a.problems, a.rounds)
