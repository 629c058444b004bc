"""Per-call cost of the exact filter as controls and obstacles grow, next to the solver it
replaced, HiGHS and qpOASES.

Scenes: a CBF filter (every obstacle constrained) on the distance index of an
m-dimensional double integrator (m controls, |u_i| <= 0.04, |v + u| <= 0.02), with K
obstacles placed around the robot so that most rows are active and a share of the
scenes have no safe control. Per cell (m, K), over the same scenes:

- safefilter compiled: ``CBF(...).compile(max_obstacles=K)``, one call per scene (the
  CPython entry point; the polynomial Goldfarb-Idnani QP and active-set LP);
- enumerating (before): the same generated problem with the C driver of commit
  ``BASELINE`` (vertex and active-set enumeration), read from git, built with the same
  flags and called through ctypes with a minimal Python step (copy in, call, copy u out:
  less than the old ``CompiledFilter`` did); without git history the column is skipped;
- HiGHS: the phase-one LP ``min t s.t. S u - t <= s, H u <= h`` by
  ``scipy.optimize.linprog(method="highs")`` on the filter's own rows, one call per scene
  (the time includes scipy's Python layer, as a user would call it);
- qpOASES: the projection QP on the same rows by ``casadi.conic("qpoases")``, one call
  per scene (dense, Python API; the infeasible scenes are skipped, qpOASES has no
  phase one).

The two compiled solvers run in child processes with a wall-clock limit, because the
enumerating one can take seconds per call: a cell that runs out of time says how many
scenes it finished and its slowest call so far is a lower bound. Each scene is called
three times by the new solver: median, p99 and max are of the first call (the machine's
noise included), "best of 3" is the slowest scene's fastest call (the solver's own worst
case, without the machine's interruptions). Also: the share of infeasible scenes, the
most solver steps, and the speed-up on the median, the mean and the median of the
infeasible scenes (where the enumeration was spent). The timing process is pinned to
one core (no migrations between calls), and Python's garbage collector is off
while a cell is timed, as in ``timeit`` (a collection's pause, about 1 ms here, belongs to
the interpreter, not to the solver).

Run: python benchmarks/filter_scaling.py [--scenes 2000] [--limit 30] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import multiprocessing as mp
import os
import sys
import time
from importlib import resources

import numpy as np

CONTROLS = (2, 3, 4, 6)
OBSTACLES = (4, 8, 16, 32, 64)


def scenes(m: int, k: int, n: int, seed: int = 0):  # type: ignore[no-untyped-def]
    """n scenes (x, obstacles, u_ref) for m controls and k obstacles near the robot."""
    rng = np.random.default_rng(seed + 1000 * m + k)
    out = []
    for _ in range(n):
        x = np.r_[rng.uniform(-0.5, 0.5, m), rng.uniform(-0.02, 0.02, m)]
        direction = rng.normal(size=(k, m))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        pos = x[:m] + direction * rng.uniform(0.1, 0.3, (k, 1))
        obs = np.c_[pos, rng.uniform(-0.015, 0.015, (k, m))]
        out.append((x, obs, rng.uniform(-0.04, 0.04, m)))
    return out


def build(m: int, k: int):  # type: ignore[no-untyped-def]
    from safefilter import CBF, ControlAffineSystem, ObstacleModel, SafetyIndex

    system = ControlAffineSystem.double_integrator(m, u_max=0.04, v_max=0.02)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(m), 0.12, 1.0)
    filt = CBF(index, gamma=0.5)
    return filt, filt.compile(max_obstacles=k)


BASELINE = "be1cb2a"
"""The last commit with the enumerating solvers (their C driver is read from it)."""


def _baseline_driver() -> str | None:
    """The enumerating C driver of :data:`BASELINE`, from git; None without the history."""
    import subprocess

    try:
        return subprocess.run(
            ["git", "show", f"{BASELINE}:safefilter/csrc/sf_filter.c"],
            capture_output=True, text=True, check=True,
            cwd=os.path.dirname(os.path.abspath(__file__)),
        ).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None


def baseline_available() -> bool:
    """Whether the enumerating solver can be built here (git and the history)."""
    return _baseline_driver() is not None


def baseline_source(filt, slots: int) -> str | None:  # type: ignore[no-untyped-def]
    """The generated C of ``filt`` with the enumerating driver of :data:`BASELINE`."""
    from safefilter.codegen import generate

    old = _baseline_driver()
    if old is None:
        return None
    source = generate(filt, slots)[0]
    driver = resources.files("safefilter").joinpath("csrc/sf_filter.c").read_text()
    return source[: source.index(driver)] + old  # the same defines and CasADi code


def _cell(m: int, k: int, n: int, queue, solver: str) -> None:  # type: ignore[no-untyped-def]
    """Time one solver on the cell's scenes, reporting as it goes."""
    if hasattr(os, "sched_setaffinity"):  # one core: no migrations between calls
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    filt, fast = build(m, k)
    call, steps = fast, None
    if solver == "old":
        import ctypes

        from safefilter.cache import build_library
        from safefilter.codegen import FILTER_CFLAGS

        source = baseline_source(filt, k)
        if source is None:
            return
        lib = ctypes.CDLL(str(build_library(source, None, FILTER_CFLAGS)[0]))
        bufs = [np.zeros(2 * m), np.zeros((k, 2 * m)), np.zeros(m), np.zeros(m),
                np.zeros(1), np.zeros(k), np.zeros(k, np.bool_), np.zeros(1, np.int32)]  # fmt: skip
        ctx = (ctypes.c_void_p * 8)(*(a.ctypes.data for a in bufs))
        lib.sf_call.argtypes = [ctypes.c_void_p, ctypes.c_int]

        def call(x, obs, u_ref):  # type: ignore[no-untyped-def]
            bufs[0][:], bufs[2][:] = x, u_ref
            bufs[1][: len(obs)] = obs
            code = lib.sf_call(ctx, len(obs))
            return code, bufs[3].copy()

    cell = scenes(m, k, n)
    if solver == "new":  # the solver steps, from one batch call on the same scenes
        xs, os_, us = (np.array([s[i] for s in cell]) for i in range(3))
        steps = int(fast.batch(xs, os_, np.ones((n, k)), us).steps.max())
    repeats = 3 if solver == "new" else 1
    for x, obs, u_ref in cell[:20]:  # warm the caches and the stack (not timed)
        call(x, obs, u_ref)
    gc.collect()
    gc.disable()  # as timeit does: a collection's pause is the interpreter's, not the solver's
    times: list[tuple[float, float, bool]] = []  # (first call, best of repeats, infeasible)
    sent = time.monotonic()
    for i, (x, obs, u_ref) in enumerate(cell):
        runs = []
        for _ in range(repeats):
            t = time.perf_counter_ns()
            res = call(x, obs, u_ref)
            runs.append((time.perf_counter_ns() - t) / 1e3)
        infeasible = (res[0] == 2) if solver == "old" else (res.status == "infeasible")
        times.append((runs[0], min(runs), bool(infeasible)))
        if time.monotonic() - sent > 1.0 or i == n - 1:  # report about once a second
            queue.put((times, steps))
            times, sent = [], time.monotonic()


def time_cell(m: int, k: int, n: int, limit: float, solver: str = "new") -> dict[str, float]:
    """One compiled solver on (m, k), in a child process stopped after ``limit`` seconds."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_cell, args=(m, k, n, queue, solver), daemon=True)
    proc.start()
    times: list[tuple[float, float, bool]] = []
    steps = None
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline and (proc.is_alive() or not queue.empty()):
        try:
            chunk, steps = queue.get(timeout=0.5)
        except Exception:  # queue.Empty: nothing yet
            continue
        times += chunk
        if len(times) >= n:
            break
    finished = len(times) >= n
    if proc.is_alive():
        proc.kill()
    proc.join()
    first = np.array([t[0] for t in times]) if times else np.array([np.nan])
    best = np.array([t[1] for t in times]) if times else np.array([np.nan])
    infeasible = np.array([t[2] for t in times], dtype=bool)
    return {
        "done": len(times),
        "finished": finished,
        "median": float(np.median(first)),
        "p99": float(np.percentile(first, 99)),
        "max": float(np.max(first)),
        "max_best": float(np.max(best)),
        "mean": float(np.mean(first)),
        "median_infeasible": float(np.median(first[infeasible])) if infeasible.any() else np.nan,
        "infeasible": float(infeasible.mean()) if times else 0.0,
        "steps": steps,
    }


@contextlib.contextmanager
def _quiet_stdout():  # type: ignore[no-untyped-def]
    """Silence C-level stdout (qpOASES prints its licence banner on first use)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def reference_times(m: int, k: int, n: int) -> dict[str, float]:
    """HiGHS (phase one) and qpOASES (projection) on the filter's own rows."""
    import casadi as ca
    from scipy.optimize import linprog

    filt, _ = build(m, k)
    highs, qpoases = [], []
    solver = None
    for x, obs, u_ref in scenes(m, k, n):
        c = filt.constraints(x, obs)[0]
        s_a, s_b = c.safety_A, c.safety_b
        h_a = np.vstack([c.input_A, np.eye(m), -np.eye(m)])
        h_b = np.r_[c.input_b, c.u_max, -c.u_min]
        a_ub = np.block([[s_a, -np.ones((len(s_a), 1))], [h_a, np.zeros((len(h_a), 1))]])
        b_ub = np.r_[s_b, h_b]
        t = time.perf_counter_ns()
        lp = linprog(np.r_[np.zeros(m), 1.0], A_ub=a_ub, b_ub=b_ub,
                     bounds=[(None, None)] * (m + 1), method="highs")  # fmt: skip
        highs.append((time.perf_counter_ns() - t) / 1e3)
        if lp.status != 0 or lp.x[-1] > 1e-9:
            continue  # infeasible: the QP has no solution
        rows = np.vstack([s_a, c.input_A])
        if solver is None:
            with _quiet_stdout():
                solver = ca.conic(
                    "proj", "qpoases",
                    {"h": ca.Sparsity.dense(m, m), "a": ca.Sparsity.dense(len(rows), m)},
                    {"printLevel": "none", "error_on_fail": False},
                )  # fmt: skip
        args = {"h": 2 * np.eye(m), "g": -2 * u_ref, "a": rows, "lba": -np.inf,
                "uba": np.r_[s_b, c.input_b], "lbx": c.u_min, "ubx": c.u_max}  # fmt: skip
        if not qpoases:
            with _quiet_stdout():
                solver(**args)
        t = time.perf_counter_ns()
        solver(**args)
        qpoases.append((time.perf_counter_ns() - t) / 1e3)
    return {
        "highs": float(np.median(highs)),
        "qpoases": float(np.median(qpoases)) if qpoases else float("nan"),
    }


def main(n: int = 2000, limit: float = 30.0, quick: bool = False) -> list[dict]:
    controls, obstacles = ((2, 3), (4, 8)) if quick else (CONTROLS, OBSTACLES)
    rows = []
    print(
        f"CBF, every obstacle constrained; {n} scenes per cell, at most {limit:.0f} s per "
        "cell and solver; microseconds per call\n"
    )
    print(
        "| controls | K | infeasible | median | p99 | max | max, best of 3 | most steps | "
        "enumerating (before): median | mean | max | speed-up: median | mean | median on "
        "infeasible | HiGHS median | qpOASES median |"
    )
    print("|" + " ---: |" * 16)
    for m in controls:
        for k in obstacles:
            new = time_cell(m, k, n, limit, "new")
            old = time_cell(m, k, n, limit, "old")
            ref = reference_times(m, k, min(n, 300))
            rows.append({"controls": m, "K": k, **new, **ref, "old": old})
            before = "| n/a | n/a | n/a | n/a | n/a | n/a"
            if old["done"]:
                partial = "" if old["finished"] else f" ({old['done']} scenes in {limit:.0f} s)"
                bound = "" if old["finished"] else ">= "
                before = (
                    f"| {old['median']:.1f}{partial} | {old['mean']:.0f} | {bound}{old['max']:.0f} "
                    f"| {old['median'] / new['median']:.0f}x | {old['mean'] / new['mean']:.0f}x "
                    f"| {old['median_infeasible'] / new['median_infeasible']:.0f}x"
                )
            print(
                f"| {m} | {k} | {100 * new['infeasible']:.0f}% | {new['median']:.1f} | "
                f"{new['p99']:.1f} | {new['max']:.0f} | {new['max_best']:.0f} | {new['steps']} "
                f"{before} | {ref['highs']:.0f} | {ref['qpoases']:.0f} |",
                flush=True,
            )
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=2000, help="scenes per cell (2000)")
    parser.add_argument("--limit", type=float, default=30.0, help="seconds per cell, solver (30)")
    parser.add_argument("--quick", action="store_true", help="2-3 controls, K 4-8")
    args = parser.parse_args()
    main(args.scenes, args.limit, args.quick)
