"""Per-call cost of the exact filter as controls and obstacles grow, next to HiGHS and qpOASES.

Scenes: a CBF filter (every obstacle constrained) on the distance index of an
m-dimensional double integrator (m controls, |u_i| <= 0.04, |v + u| <= 0.02), with K
obstacles placed around the robot so that most rows are active and a share of the
scenes have no safe control. Per cell (m, K), over the same scenes:

- safefilter compiled: ``CBF(...).compile(max_obstacles=K)``, one call per scene;
- HiGHS: the phase-one LP ``min t s.t. S u - t <= s, H u <= h`` by
  ``scipy.optimize.linprog(method="highs")`` on the filter's own rows, one call per scene
  (the time includes scipy's Python layer, as a user would call it);
- qpOASES: the projection QP on the same rows by ``casadi.conic("qpoases")``, one call
  per scene (dense, Python API; the infeasible scenes are skipped, qpOASES has no
  phase one).

Each cell runs in a child process with a wall-clock limit, because today's solver
enumerates vertices and active sets and a single call can take seconds: a cell that
runs out of time says how many scenes it finished and its slowest call so far is a
lower bound. Reported: median, p99 and max microseconds per call, and the share of
infeasible scenes.

Run: python benchmarks/filter_scaling.py [--scenes 2000] [--limit 60] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import sys
import time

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


def _cell(m: int, k: int, n: int, queue) -> None:  # type: ignore[no-untyped-def]
    """Time the compiled filter on the cell's scenes, reporting as it goes."""
    _, fast = build(m, k)
    times, infeasible = [], 0
    cell = scenes(m, k, n)
    last = cell[-1][0]
    for x, obs, u_ref in cell:
        t = time.perf_counter_ns()
        res = fast(x, obs, u_ref)
        times.append((time.perf_counter_ns() - t) / 1e3)
        infeasible += res.status == "infeasible"
        if len(times) == 50 or x is last:
            queue.put((times, infeasible))
            times, infeasible = [], 0


def time_cell(m: int, k: int, n: int, limit: float) -> dict[str, float]:
    """The compiled filter on (m, k), in a child process stopped after ``limit`` seconds."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_cell, args=(m, k, n, queue), daemon=True)
    proc.start()
    times: list[float] = []
    infeasible = 0
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline and (proc.is_alive() or not queue.empty()):
        try:
            chunk, inf = queue.get(timeout=0.5)
        except Exception:  # queue.Empty: nothing yet
            continue
        times += chunk
        infeasible += inf
        if len(times) >= n:
            break
    finished = len(times) >= n
    if proc.is_alive():
        proc.kill()
    proc.join()
    t = np.array(times) if times else np.array([np.nan])
    return {
        "done": len(times),
        "finished": finished,
        "median": float(np.median(t)),
        "p99": float(np.percentile(t, 99)),
        "max": float(np.max(t)),
        "infeasible": infeasible / max(len(times), 1),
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


def main(n: int = 2000, limit: float = 60.0, quick: bool = False) -> list[dict]:
    controls, obstacles = ((2, 3), (4, 8)) if quick else (CONTROLS, OBSTACLES)
    rows = []
    print(
        f"CBF, every obstacle constrained; {n} scenes per cell, at most {limit:.0f} s per "
        "cell for the compiled filter; microseconds per call\n"
    )
    print(
        "| controls | K | scenes | infeasible | median | p99 | max | HiGHS median | "
        "qpOASES median |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for m in controls:
        for k in obstacles:
            cell = time_cell(m, k, n, limit)
            ref = reference_times(m, k, min(n, 300))
            rows.append({"controls": m, "K": k, **cell, **ref})
            done = f"{cell['done']}" + ("" if cell["finished"] else " (time limit)")
            bound = "" if cell["finished"] else ">= "
            print(
                f"| {m} | {k} | {done} | {100 * cell['infeasible']:.0f}% | "
                f"{cell['median']:.1f} | {cell['p99']:.1f} | {bound}{cell['max']:.0f} | "
                f"{ref['highs']:.0f} | {ref['qpoases']:.0f} |",
                flush=True,
            )
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=2000, help="scenes per cell (2000)")
    parser.add_argument("--limit", type=float, default=60.0, help="seconds per cell (60)")
    parser.add_argument("--quick", action="store_true", help="2-3 controls, K 4-8")
    args = parser.parse_args()
    main(args.scenes, args.limit, args.quick)
