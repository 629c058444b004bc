"""The filters' laws, as checks against solvers the filters do not use.

Every check raises ``AssertionError`` with the numbers when a law fails. The
independent solvers are HiGHS for the phase-one linear program and qpOASES for the projection QP
(both through CasADi's ``conic`` interface); the filters use neither.

1. soundness: "passthrough"/"projected" results meet every constraint; u lies in U(x);
2. exact infeasibility: "infeasible" iff the phase-one optimum t* > 0, and the slack and
   the least-violating control's violation equal t* (it is optimal for phase one; which
   of the phase-one optima is closest to u_ref is checked on well-conditioned problems
   in tests/test_qp.py, since nearly parallel rows make that point ill-posed);
3. minimality: no control in the constraint set is closer to u_ref than a projected u;
4. passthrough: no constraint active and u_ref in U(x) gives u == u_ref exactly;
5./6. :func:`rollout` simulates the closed loop for the invariance laws;
7. a CLF never weakens a barrier (:func:`check_clf_laws`): with CLFs the call is infeasible
   exactly when it is without, with the same slack, and otherwise meets every barrier row;
   its CLF rows hold with the relaxation it reports, and its ``(u, delta)`` is the QP's
   optimum by qpOASES.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from safefilter import Constraints, FilterResult

TOL = 1e-8
"""Feasibility tolerance of the checks, in the units of the constraint rows."""
BORDER = 1e-9
"""Phase-one optima within this of 0 may be reported either way."""
_HIGHS = {
    "highs": {
        "output_flag": False,
        "primal_feasibility_tolerance": 1e-10,
        "dual_feasibility_tolerance": 1e-10,
    },
    "error_on_fail": False,
}
_QPOASES = {"printLevel": "none", "error_on_fail": False}
_solvers: dict[tuple[str, str, int, int], Any] = {}


def _conic(kind: str, rows: int, cols: int, plugin: str = "highs") -> Any:
    key = (plugin, kind, rows, cols)
    if key not in _solvers:
        h = ca.Sparsity(cols, cols) if kind == "lp" else ca.Sparsity.dense(cols, cols)
        opts: dict[str, Any] = _HIGHS if plugin == "highs" else _QPOASES
        _solvers[key] = ca.conic(kind, plugin, {"a": ca.Sparsity.dense(rows, cols), "h": h}, opts)
    return _solvers[key]


def independent_min_violation(c: Constraints) -> float:
    """t* = min over u in U(x) of max_i (S_i u - s_i), by HiGHS (-inf where an unbounded
    control box lets every row be met with any room)."""
    k, m = c.safety_b.size, c.u_min.size
    a = np.vstack(
        [
            np.hstack([c.safety_A, -np.ones((k, 1))]),
            np.hstack([c.input_A, np.zeros((c.input_b.size, 1))]),
        ]
    )
    b = np.concatenate([c.safety_b, c.input_b])
    lp = _conic("lp", a.shape[0], m + 1)
    sol = lp(
        g=np.r_[np.zeros(m), 1.0],
        a=a,
        lba=-np.inf,
        uba=b,
        lbx=np.r_[c.u_min, -np.inf],
        ubx=np.r_[c.u_max, np.inf],
    )
    status = lp.stats()["return_status"]
    if status == "Unbounded":  # an unbounded control box: every row can be met with room
        return -np.inf
    assert status == "Optimal", f"HiGHS phase one ended with {status}"
    return float(np.asarray(sol["x"])[-1, 0])


def independent_projection(
    q: NDArray[np.float64], u_ref: NDArray[np.float64], c: Constraints, relax: float = 0.0
) -> NDArray[np.float64]:
    """argmin (u - u_ref)^T Q (u - u_ref) s.t. S u <= s + relax, u in U(x).

    By qpOASES (an exact active-set method; HiGHS's QP stops early on numbers this
    small), and by HiGHS where qpOASES gives up.
    """
    a = np.vstack([c.safety_A, c.input_A])
    b = np.concatenate([c.safety_b + relax, c.input_b])
    m = c.u_min.size
    if a.shape[0] == 0:
        a, b = np.zeros((1, m)), np.ones(1)
    statuses = []
    for plugin in ("qpoases", "highs"):
        qp = _conic("qp", a.shape[0], m, plugin)
        sol = qp(h=2 * q, g=-2 * q @ u_ref, a=a, lba=-np.inf, uba=b, lbx=c.u_min, ubx=c.u_max)
        if qp.stats()["success"]:
            return np.asarray(sol["x"]).ravel()
        statuses.append(f"{plugin}: {qp.stats()['return_status']}")
    raise AssertionError(f"no independent solver solved the projection ({statuses})")


def check_laws(
    q: NDArray[np.float64], u_ref: NDArray[np.float64], c: Constraints, result: FilterResult
) -> None:
    """Laws 1-4 for one result, given the rows ``c`` and metric ``q`` it was solved with."""
    u = result.u
    assert np.all(np.isfinite(u)), f"u is not finite: {u}"
    assert c.hard_violation(u) <= TOL, f"u={u} leaves U(x) by {c.hard_violation(u):.3g}"
    t_star = independent_min_violation(c) if c.safety_b.size else -np.inf
    if result.status == "infeasible":
        assert t_star > -BORDER, f"reported infeasible, but HiGHS finds t*={t_star:.3g} <= 0"
        assert abs(result.slack - t_star) <= 1e-7 * max(1.0, abs(t_star)) + 1e-10, (
            f"slack {result.slack:.12g} differs from HiGHS's t*={t_star:.12g}"
        )
        viol = c.safety_violation(u)
        assert abs(viol - t_star) <= 1e-7, f"u violates by {viol:.3g}, t*={t_star:.3g}"
        return
    assert t_star <= BORDER, f"reported {result.status}, but HiGHS finds t*={t_star:.3g} > 0"
    assert result.slack == 0.0
    assert c.safety_violation(u) <= TOL, (
        f"{result.status} u={u} violates a safety row by {c.safety_violation(u):.3g}"
    )
    if result.status == "passthrough":
        assert np.array_equal(u, u_ref), f"passthrough changed u_ref={u_ref} to {u}"
        return
    # minimality: no control the independent solver finds in the set is closer; costs are
    # compared, not points, since a flat metric (adapted SSA) leaves the point ill-posed
    best = independent_projection(q, u_ref, c)
    if c.safety_violation(best) <= TOL and c.hard_violation(best) <= TOL:
        cost_u, cost_best = ((v - u_ref) @ q @ (v - u_ref) for v in (u, best))
        assert cost_u <= cost_best * (1 + 1e-6) + 1e-14, (
            f"projected u={u} costs {cost_u:.9g}; the independent solver finds {best} "
            f"costing {cost_best:.9g}"
        )
    nothing_active = c.safety_b.size == 0 or np.all(c.safety_A @ u_ref <= c.safety_b)
    in_set = c.hard_violation(u_ref) <= 0
    assert not (nothing_active and in_set), "u_ref met every row but was changed"


def check_clf_laws(
    filt: Any, plain: Any, x: NDArray, obstacles: NDArray, u_ref: Any, run: Any = None
) -> None:
    """Law 7 for one call of ``filt`` (a filter with CLFs; ``run``: its compiled form, if
    that is what is checked) against ``plain`` (the same barriers without them) at
    ``(x, obstacles, u_ref)``."""
    tracked, bare = (run or filt)(x, obstacles, u_ref), plain(x, obstacles, u_ref)
    c, _, _ = filt.constraints(x, obstacles)
    u = tracked.u
    assert c.hard_violation(u) <= TOL, f"u={u} leaves U(x) by {c.hard_violation(u):.3g}"
    assert (tracked.status == "infeasible") == (bare.status == "infeasible"), (
        f"with CLFs the call is {tracked.status}, without {bare.status}"
    )
    if tracked.status == "infeasible":
        assert abs(tracked.slack - bare.slack) <= 1e-9 * max(1.0, bare.slack), (
            f"slack {tracked.slack:.12g} with CLFs, {bare.slack:.12g} without"
        )
        return
    assert c.safety_violation(u) <= TOL, f"with CLFs u={u} violates a barrier row"
    delta = tracked.clf_relaxation
    assert delta is not None and np.all(delta >= -TOL), f"relaxation {delta}"
    for clf, d in zip(filt.clfs, delta, strict=True):
        v, lf, lg, gamma = clf.evaluate(x)
        assert lf + lg @ u <= -gamma + d + TOL * max(1.0, abs(gamma), abs(lf)), (
            f"CLF {clf.name!r}: V_dot={lf + lg @ u:.9g} above -gamma(V) + delta = {-gamma + d:.9g}"
        )
    ua = None if u_ref is None else np.asarray(u_ref, dtype=float)
    q, z_ref, cz = filt._qp(np.asarray(x, float), np.asarray(obstacles, float), ua, c)
    z = np.concatenate([u, delta * filt._s_scale])
    best = independent_projection(q, z_ref, cz)
    if cz.safety_violation(best) <= TOL and cz.hard_violation(best) <= TOL:
        cost_z, cost_best = ((v - z_ref) @ q @ (v - z_ref) for v in (z, best))
        assert cost_z <= cost_best * (1 + 1e-6) + 1e-12, (
            f"(u, s)={z} costs {cost_z:.9g}; qpOASES finds {best} costing {cost_best:.9g}"
        )


@dataclass(frozen=True)
class Rollout:
    """A closed-loop simulation: phi and distance per step and obstacle, statuses."""

    phi: NDArray[np.float64]
    distance: NDArray[np.float64]
    status: list[str]
    robot: NDArray[np.float64]
    active: NDArray[np.bool_] | None = None
    """(T, K): which obstacles the filter constrained at each step."""


def rollout(
    filt: Any,
    phi_fn: Any,
    x0: NDArray[np.float64],
    obstacles0: NDArray[np.float64],
    policy: Any,
    duration: float,
    dt: float,
) -> Rollout:
    """Continuous time, approximated by small zero-order-hold steps.

    The robot is a double integrator (exact under a constant u); obstacles move at
    constant velocity. Every ``dt`` the filter gets ``u_ref = policy(x)`` (or ``policy``
    itself if it is an array).
    """
    x, obs = x0.astype(float).copy(), obstacles0.astype(float).copy()
    n = int(round(duration / dt))
    phis, dists, statuses, robot, active = [], [], [], [], []
    for _ in range(n):
        phis.append([float(phi_fn(x, o)) for o in obs])
        dists.append(np.linalg.norm(obs[:, :2] - x[:2], axis=1))
        robot.append(x.copy())
        u_ref = policy(x) if callable(policy) else policy
        r = filt(x, obs, u_ref)
        statuses.append(r.status)
        active.append(np.asarray(r.active, dtype=bool))
        x[:2] += x[2:] * dt + 0.5 * r.u * dt * dt
        x[2:] += r.u * dt
        obs[:, :2] += obs[:, 2:] * dt
    return Rollout(
        np.array(phis), np.array(dists), statuses, np.array(robot), np.array(active, dtype=bool)
    )


@dataclass(frozen=True)
class Simulation:
    """A closed loop of any control-affine system, with or without obstacles.

    Attributes: ``t`` (T,), ``x`` (T, n) states, ``obstacles`` (T, K, n_o), ``u`` (T-1, m)
    applied controls, ``status`` (T-1,) the filter's statuses, ``phi`` (T, K) the first
    per-obstacle index's phi per obstacle as written (not lifted; (T, 0) without one),
    ``rows`` (T, R) every row of the filter as it constrains them (lifted where the index
    lifts it, the order of ``FilterResult.rows``), ``u_ref`` (T-1, m) the references.
    """

    t: NDArray[np.float64]
    x: NDArray[np.float64]
    obstacles: NDArray[np.float64]
    u: NDArray[np.float64]
    status: list[str]
    phi: NDArray[np.float64]
    rows: NDArray[np.float64] | None = None
    u_ref: NDArray[np.float64] | None = None


def simulate(
    filt: Any,
    x0: NDArray[np.float64],
    obstacles0: NDArray[np.float64] | None,
    policy: Any,
    duration: float,
    dt: float,
    substeps: int = 10,
) -> Simulation:
    """Integrate ``x_dot = f(x) + g(x) u`` (RK4, ``substeps`` per control period ``dt``)
    with ``u = filt(x, obstacles, policy(x, t))`` held for ``dt``; the obstacles move
    as their model says (forward Euler over ``dt``: exact at constant velocity).
    ``obstacles0`` is None for a filter without per-obstacle indices; ``policy`` is None
    for a filter with a cost (its ``u_ref`` is None, and the cost's own minimiser is
    recorded as the reference)."""
    plain = filt if hasattr(filt, "indices") else filt.filter
    system = plain.system
    dyn = system.dynamics_fn
    model = plain.obstacle
    if model is not None:
        obs_dot = ca.Function("o_dot", [model.state], [model.state_dot])
        phi_fn = ca.Function("phi", [system.state, model.state], [plain.index.base_phi])
    n_o = plain.n_obstacle

    def rate(x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        f, g = dyn(x)
        return (np.asarray(f).ravel() + np.asarray(g) @ u).astype(float)

    def phis(x: NDArray[np.float64], obs: NDArray[np.float64]) -> tuple[list[float], Any]:
        per = [float(phi_fn(x, o)) for o in obs] if model is not None else []
        with np.errstate(all="ignore"):
            rows = plain.evaluate_index(x, obs)[0] if len(obs) or n_o == 0 else np.zeros(0)
        return per, rows

    x = np.asarray(x0, float).copy()
    obs = np.zeros((0, n_o)) if obstacles0 is None else np.asarray(obstacles0, float).copy()
    n = int(round(duration / dt))
    xs, os_, us, refs, st, ph, rows = [x.copy()], [obs.copy()], [], [], [], [], []
    p, r_ = phis(x, obs)
    ph.append(p)
    rows.append(r_)
    h = dt / substeps
    for k in range(n):
        u_ref = None if policy is None else np.asarray(policy(x, k * dt), float)
        r = filt(x, obs if model is not None else None, u_ref)
        refs.append(plain.cost.reference(x) if u_ref is None else u_ref)
        us.append(r.u.copy())
        st.append(r.status)
        for _ in range(substeps):
            k1 = rate(x, r.u)
            k2 = rate(x + 0.5 * h * k1, r.u)
            k3 = rate(x + 0.5 * h * k2, r.u)
            k4 = rate(x + h * k3, r.u)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if model is not None and len(obs):
            obs = obs + dt * np.array([np.asarray(obs_dot(o)).ravel() for o in obs])
        xs.append(x.copy())
        os_.append(obs.copy())
        p, r_ = phis(x, obs)
        ph.append(p)
        rows.append(r_)
    t = np.arange(n + 1, dtype=np.float64) * dt
    return Simulation(
        t,
        np.array(xs),
        np.array(os_),
        np.array(us),
        st,
        np.array(ph).reshape(n + 1, -1),
        np.array(rows).reshape(n + 1, -1),
        np.array(refs),
    )


def silent_collisions(
    run: Rollout, d_min: float, window: int, tol: float = 1e-4
) -> tuple[int, int]:
    """Law 6 on one rollout: ``(checks, violations)``.

    Every (step t, obstacle j) with the distance below ``d_min - tol`` is a check; it is
    excused only when the filter reported "infeasible" with obstacle j constrained at
    some step in ``[t - window, t]``. Any other such step is a violation: the filter let
    the robot inside d_min of j without saying it had no safe control.
    """
    if run.active is None:
        raise ValueError("the rollout has no active flags; make it with verify.laws.rollout.")
    infeasible = np.array([s == "infeasible" for s in run.status])
    checks = violations = 0
    for t, j in zip(*np.nonzero(run.distance < d_min - tol), strict=True):
        checks += 1
        lo = max(0, t - window)
        if not np.any(infeasible[lo : t + 1] & run.active[lo : t + 1, j]):
            violations += 1
    return checks, violations
