"""Microseconds per solved SSA problem, five ways, on the same problems in one process.

Problems: the paper's index (d_min 0.12, k 1, eta 0.5) and bounds (|u| <= 0.04,
|v + u| <= 0.02), three obstacles with phi >= 0 around the robot, feasible.

Rows:
  naive NumPy + cvxopt   hand-written derivatives, QP matrices rebuilt every call (the
                         way the paper's reference code does it)
  CasADi qpsol (qpOASES) derivatives from a CasADi Function, QP by ca.conic, Python API
  safefilter uncompiled  SSA(...)(x, obstacles, u_ref)
  safefilter compiled    SSA(...).compile(max_obstacles=8), one call per problem
  compiled, batched      .batch(...) on N = 4096 problems, time per problem

Run: python benchmarks/filter_speed.py [--problems 2000] [--batch 4096]
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import numpy as np

from safefilter import SSA, ControlAffineSystem, ObstacleModel, SafetyIndex

D_MIN, K, ETA, U_MAX, V_MAX, SLOTS = 0.12, 1.0, 0.5, 0.04, 0.02, 8


def make_problems(n: int, seed: int = 0):
    """n feasible scenes, each with exactly three obstacles with phi >= 0."""
    system = ControlAffineSystem.double_integrator(2, U_MAX, V_MAX)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), D_MIN, K)
    ssa = SSA(index, ETA)
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        x = np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.02, 0.02, 2)]
        obs = np.c_[x[:2] + rng.uniform(-0.14, 0.14, (3, 2)), rng.uniform(-0.01, 0.01, (3, 2))]
        u_ref = rng.uniform(-0.005, 0.005, 2)
        if np.all(index.evaluate(x, obs)[0] >= 0) and ssa(x, obs, u_ref).status == "projected":
            out.append((x, obs, u_ref))
    return ssa, out


def naive_filter():
    """The research-code way: NumPy derivatives by hand, a fresh cvxopt QP per call."""
    from cvxopt import matrix, solvers

    solvers.options["show_progress"] = False

    def filt(x, obstacles, u_ref):
        rows, rhs = [], []
        for o in obstacles:
            dp, dv = x[:2] - o[:2], x[2:] - o[2:]
            d = np.sqrt(dp @ dp)
            d_dot = dp @ dv / d
            phi = D_MIN**2 - d**2 - K * d_dot
            if phi < 0:
                continue
            dd_dp = (dv - d_dot * dp / d) / d  # gradient of d_dot w.r.t. robot position
            grad_p = -2 * dp - K * dd_dp
            grad_v = -K * dp / d
            lf = grad_p @ dv  # includes the obstacle's motion through dv
            rows.append(grad_v)
            rhs.append(-ETA * phi - lf)
        eye = np.eye(2)
        g = np.vstack(rows + [eye, -eye, eye, -eye])
        h = np.r_[rhs, [U_MAX] * 4, V_MAX - x[2:], V_MAX + x[2:]]
        sol = solvers.qp(matrix(2 * eye), matrix(-2 * u_ref), matrix(g), matrix(h))
        return np.array(sol["x"]).ravel()

    return filt


def casadi_qpsol_filter(index: SafetyIndex):
    """Derivatives from a CasADi Function, the QP by ca.conic (qpOASES), all via Python."""
    n_rows = 3 + 2
    solver = ca.conic(
        "ssa",
        "qpoases",
        {"h": ca.Sparsity.dense(2, 2), "a": ca.Sparsity.dense(n_rows, 2)},
        {"printLevel": "none", "error_on_fail": False},
    )
    lie = index.function.map(3)
    h = 2 * np.eye(2)

    def filt(x, obstacles, u_ref):
        phi, lf, lg = (np.asarray(v) for v in lie(x, obstacles.T))
        a = np.vstack([lg.T, np.eye(2)])
        uba = np.r_[-lf.ravel() - ETA * phi.ravel(), V_MAX - x[2:]]
        lba = np.r_[[-np.inf] * 3, -V_MAX - x[2:]]
        sol = solver(h=h, g=-2 * u_ref, a=a, lba=lba, uba=uba, lbx=-U_MAX, ubx=U_MAX)
        return np.asarray(sol["x"]).ravel()

    return filt


def batch_arrays(problems, slots: int):  # type: ignore[no-untyped-def]
    """The problems as ``batch`` arrays: states, obstacle slots, mask, references."""
    n, k = len(problems), problems[0][1].shape[0]
    obs, mask = np.zeros((n, slots, 4)), np.zeros((n, slots))
    obs[:, :k] = np.array([p[1] for p in problems])
    mask[:, :k] = 1.0
    return np.array([p[0] for p in problems]), obs, mask, np.array([p[2] for p in problems])


def time_each(fn, problems):
    times = np.empty(len(problems))
    outs = []
    for i, (x, obs, u_ref) in enumerate(problems):
        t = time.perf_counter_ns()
        outs.append(fn(x, obs, u_ref))
        times[i] = time.perf_counter_ns() - t
    return times / 1e3, outs


def main(n_problems: int = 2000, n_batch: int = 4096, repeats: int = 30) -> list[tuple]:
    ssa, problems = make_problems(max(n_problems, 1))
    fast = ssa.compile(max_obstacles=SLOTS)
    reference = [ssa(*p).u for p in problems]
    rows = []
    for name, fn, get_u in [
        ("naive NumPy + cvxopt", naive_filter(), lambda r: r),
        ("CasADi qpsol (qpOASES), Python API", casadi_qpsol_filter(ssa.index), lambda r: r),
        ("safefilter uncompiled", ssa, lambda r: r.u),
        ("safefilter compiled, single calls", fast, lambda r: r.u),
    ]:
        time_each(fn, problems[:50])  # warm-up
        us, outs = time_each(fn, problems)
        err = max(np.max(np.abs(get_u(o) - u)) for o, u in zip(outs, reference, strict=True))
        rows.append((name, np.median(us), np.percentile(us, 99), err))

    _, batch_problems = make_problems(n_batch, seed=1) if n_batch != n_problems else (0, problems)
    nb = len(batch_problems)
    xs, obs, mask, urefs = batch_arrays(batch_problems, SLOTS)
    fast.batch(xs, obs, mask, urefs)
    per = []
    for _ in range(repeats):
        t = time.perf_counter_ns()
        res = fast.batch(xs, obs, mask, urefs)
        per.append((time.perf_counter_ns() - t) / 1e3 / nb)
    err = max(np.max(np.abs(res.u[i] - fast(*batch_problems[i]).u)) for i in range(min(nb, 200)))
    rows.append(
        (f"safefilter compiled, batched (N = {nb})", np.median(per), np.percentile(per, 99), err)
    )

    naive = rows[0][1]
    print(
        f"SSA filter, 3 active obstacles of {SLOTS} slots, {len(problems)} problems "
        f"(batch: {nb} x {repeats} repeats)\n"
    )
    print("| method | median us | p99 us | speed-up vs naive (median) | max abs u error |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, med, p99, err in rows:
        print(f"| {name} | {med:.2f} | {p99:.2f} | {naive / med:.0f}x | {err:.1e} |")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--problems", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    main(args.problems, args.batch, args.repeats)
