"""The projection QP, the exact phase-one decision, and the least-violating control.

Every filter ends in the same problem: with the safety rows ``S u <= s`` and the hard
rows ``H u <= h`` (the control box and the state-dependent input constraints)::

    minimize    (u - u_ref)^T Q (u - u_ref)
    subject to  S u <= s,  H u <= h

The QP is solved with the Goldfarb-Idnani dual active-set method, which starts at
``u_ref`` and adds violated rows one at a time; it either reaches the optimum or
produces a certificate that the rows are inconsistent. Its answer is checked against the
KKT conditions; where round-off defeats it (nearly parallel rows) every active set of up
to m rows is tried instead, which is exact for the few controls of a filter. When the
method reports the rows inconsistent, the phase-one linear program::

    t* = minimize_{u, t} t   subject to  S u - t <= s,  H u <= h

is solved exactly, by enumerating its vertices where they are few and otherwise by the
active-set method of :mod:`safefilter.lp` (polynomial, its optimality certificate
checked), and the least-violating control is the point of ``{S u <= s + t*, H u <= h}``
closest to ``u_ref``. Safety rows are never
loosened without the result saying so.

Every finite ``u_ref`` gets the exact projection: one further than :data:`FAR_FIELD`
box widths from the control box's centre is solved in exact rational arithmetic
(:mod:`safefilter.qp_exact`), where double rounding would otherwise show.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import NDArray

from .errors import EmptyControlSetError
from .result import Status

log = logging.getLogger("safefilter.qp")

FEAS_TOL = 1e-12
"""Violation (of a row scaled to unit norm) below which a row counts as met."""
INFEASIBLE_TOL = 1e-12
"""Phase-one optimum (relative to the rows' size) above which the problem is infeasible."""
RELAX_TOL = 1e-12
"""Relative widening of the rows relaxed to t*, so round-off cannot make them inconsistent."""
FAR_FIELD = 1e3
"""A u_ref further than this many box widths from the box centre (in some axis) is
projected exactly (the C code's SF_FAR_FIELD is the same number)."""


@dataclass(frozen=True)
class Constraints:
    """Linear constraints on the control at one state.

    Attributes:
        safety_A, safety_b: the safety rows ``safety_A u <= safety_b``, one per active obstacle.
        u_min, u_max: the control box.
        input_A, input_b: the state-dependent input constraints as rows ``input_A u <= input_b``.
    The box and the input rows together are the control set U(x); they are never relaxed.
    """

    safety_A: NDArray[np.float64]
    safety_b: NDArray[np.float64]
    u_min: NDArray[np.float64]
    u_max: NDArray[np.float64]
    input_A: NDArray[np.float64]
    input_b: NDArray[np.float64]

    @cached_property
    def hard_A(self) -> NDArray[np.float64]:
        """All control-set rows: the box, then the input constraints."""
        eye = np.eye(self.u_min.size)
        return np.vstack([eye, -eye, self.input_A])

    @cached_property
    def hard_b(self) -> NDArray[np.float64]:
        """Right-hand sides of :attr:`hard_A`."""
        return np.concatenate([self.u_max, -self.u_min, self.input_b])

    def safety_violation(self, u: NDArray[np.float64]) -> float:
        """The largest ``safety_A u - safety_b`` (-inf without safety rows)."""
        if self.safety_b.size == 0:
            return -np.inf
        return float(np.max(self.safety_A @ u - self.safety_b))

    def hard_violation(self, u: NDArray[np.float64]) -> float:
        """The largest ``hard_A u - hard_b`` (<= 0 when u is in the control set)."""
        return float(np.max(self.hard_A @ u - self.hard_b))


@dataclass(frozen=True)
class Projection:
    """The outcome of :func:`project`."""

    u: NDArray[np.float64]
    status: Status
    slack: float


def _normalized(a: NDArray[np.float64], b: NDArray[np.float64]):  # type: ignore[no-untyped-def]
    norms = np.linalg.norm(a, axis=1)
    keep = norms > 1e-300
    if np.any(~keep & (b < -FEAS_TOL)):
        return None  # a row 0 <= b < 0: no u can meet it
    a, b, norms = a[keep], b[keep], norms[keep]
    return a / norms[:, None], b / norms


def solve_qp(
    q: NDArray[np.float64],
    u_ref: NDArray[np.float64],
    a: NDArray[np.float64],
    b: NDArray[np.float64],
) -> NDArray[np.float64] | None:
    """Minimize ``(u - u_ref)^T Q (u - u_ref)`` s.t. ``a u <= b``; None if inconsistent.

    Goldfarb-Idnani dual active set on rows scaled to unit norm, its answer checked
    against the KKT conditions; where round-off defeats it (nearly parallel rows), every
    active set of up to m rows is tried instead, which is exact. ``Q`` must be
    symmetric positive definite. A None is a claim the caller confirms (phase one).
    """
    rows = _normalized(a, b)
    if rows is None:
        return None
    n, rhs = -rows[0], -rows[1]  # n_i . u >= rhs_i
    q_inv = np.linalg.inv(q)
    found = _goldfarb_idnani(q_inv, np.asarray(u_ref, dtype=float), n, rhs)
    if found is None:
        return None
    u, active, lam = found
    if _kkt_holds(q, u_ref, n, rhs, u, active, lam):
        return u
    log.debug("active-set QP failed its KKT check; enumerating active sets")
    return enumerate_qp(q, u_ref, a, b)


def _goldfarb_idnani(q_inv, u_ref, n, rhs):  # type: ignore[no-untyped-def]
    """(u, active rows, multipliers), or None for a certificate of inconsistency."""
    u = u_ref.copy()
    active: list[int] = []
    lam: list[float] = []
    max_iter = 10 * (len(rhs) + u.size) + 50
    for _ in range(max_iter):
        slack = n @ u - rhs
        slack[active] = np.inf
        if slack.size == 0:
            return u, active, lam
        p = int(np.argmin(slack))
        if slack[p] >= -FEAS_TOL:
            return u, active, lam
        lam_p = 0.0
        n_p = n[p]
        while True:
            if active:
                na = n[active]
                r = np.linalg.solve(na @ q_inv @ na.T, na @ q_inv @ n_p)
                z = q_inv @ (n_p - na.T @ r)
            else:
                r = np.zeros(0)
                z = q_inv @ n_p
            t1, drop = np.inf, -1
            r_tol = 1e-12 * max(1.0, float(np.max(np.abs(r), initial=0.0)))
            for j, rj in enumerate(r):
                if rj > r_tol and lam[j] / rj < t1:
                    t1, drop = lam[j] / rj, j
            zn = float(z @ n_p)
            t2 = -(n_p @ u - rhs[p]) / zn if zn > 1e-10 * float(n_p @ q_inv @ n_p) else np.inf
            if not np.isfinite(t1) and not np.isfinite(t2):
                return None  # n_p is a nonnegative combination of active rows: inconsistent
            t = min(t1, t2)
            if np.isfinite(t2):
                u = u + t * z
            lam = [lj - t * rj for lj, rj in zip(lam, r, strict=True)]
            lam_p += t
            if t2 <= t1:
                active.append(p)
                lam.append(lam_p)
                break
            del active[drop], lam[drop]
    return u, [], []  # out of steps: the KKT check fails and the exact method takes over


KKT_TOL = 1e-9
"""Relative tolerance of the check of an active-set answer."""


def _kkt_holds(q, u_ref, n, rhs, u, active, lam) -> bool:  # type: ignore[no-untyped-def]
    """Feasible, lam >= 0 and stationary, Q (u - u_ref) = sum_j lam_j n_j, to KKT_TOL.

    Only the active rows' feasibility is checked: the method stops only once every other
    row holds. Stationarity is relative to |Q (u - u_ref)| alone: when huge multipliers
    cancel (nearly parallel rows) the check fails and the exact enumeration decides.
    """
    if active and np.min(n[active] @ u - rhs[active]) < -KKT_TOL:
        return False
    grad = q @ (u - u_ref)
    lam_a = np.asarray(lam, dtype=float)
    resid = grad - n[active].T @ lam_a if active else grad
    scale = float(np.linalg.norm(grad))
    if active and np.any(lam_a < -KKT_TOL * scale):
        return False
    return bool(float(np.linalg.norm(resid)) <= KKT_TOL * scale + 1e-18)


def enumerate_qp(
    q: NDArray[np.float64],
    u_ref: NDArray[np.float64],
    a: NDArray[np.float64],
    b: NDArray[np.float64],
) -> NDArray[np.float64] | None:
    """The QP of :func:`solve_qp` solved exactly by trying every active set of <= m rows.

    For each set S of independent rows the minimiser on {n_S u = rhs_S} is computed; the
    feasible candidate of least cost is the optimum. None when no candidate is feasible.
    """
    rows = _normalized(a, b)
    if rows is None:
        return None
    n, rhs = -rows[0], -rows[1]
    q_inv = np.linalg.inv(q)
    m = u_ref.size
    best, best_cost = None, np.inf
    for size in range(0, min(m, len(rhs)) + 1):
        for subset in itertools.combinations(range(len(rhs)), size):
            if size == 0:
                u = np.array(u_ref, dtype=float)
            else:
                ns = n[list(subset)]
                mat = ns @ q_inv @ ns.T
                if abs(np.linalg.det(mat)) <= 1e-12:
                    continue
                mu = np.linalg.solve(mat, rhs[list(subset)] - ns @ u_ref)
                u = u_ref + q_inv @ ns.T @ mu
            if rhs.size and np.min(n @ u - rhs) < -1e-10:
                continue
            cost = float((u - u_ref) @ q @ (u - u_ref))
            if cost < best_cost:
                best, best_cost = u, cost
    return best


@lru_cache(maxsize=256)
def _vertex_subsets(n_rows: int, n_safety: int, size: int) -> NDArray[np.intp]:
    subsets = [c for c in itertools.combinations(range(n_rows), size) if c[0] < n_safety]
    return np.array(subsets, dtype=np.intp).reshape(-1, size)


ENUMERATE_LIMIT = 20_000
"""Above this many candidate vertices the phase one is solved by the active-set LP
(:mod:`safefilter.lp`) instead of by enumeration."""


def min_violation(c: Constraints) -> tuple[float, NDArray[np.float64]]:
    """Solve the phase-one LP exactly: ``t* = min_{u in U} max_i (S_i u - s_i)``.

    Returns ``(t*, u*)`` for a vertex ``u*`` attaining it. The LP in (u, t) has its
    optimum at a vertex where m + 1 rows are tight, at least one a safety row. With few
    rows every such vertex is computed and the best feasible one kept; with more (over
    :data:`ENUMERATE_LIMIT` candidates) the active-set method of :mod:`safefilter.lp`
    walks to it and its optimality certificate is checked.

    Raises:
        EmptyControlSetError: the hard rows alone admit no control.
        SolverError: the active-set method's certificate does not check.
    """
    m = c.hard_A.shape[1]
    k = c.safety_b.size
    rows = np.vstack(
        [
            np.hstack([c.safety_A, -np.ones((k, 1))]),
            np.hstack([c.hard_A, np.zeros((c.hard_b.size, 1))]),
        ]
    )
    rhs = np.concatenate([c.safety_b, c.hard_b])
    norms = np.linalg.norm(rows, axis=1)
    keep = norms > 1e-300
    rows_n, rhs_n = rows / np.where(keep, norms, 1.0)[:, None], rhs / np.where(keep, norms, 1.0)
    if k and math.comb(rhs.size, m + 1) > ENUMERATE_LIMIT:
        return _min_violation_lp(c, rows_n, rhs_n)
    subsets = _vertex_subsets(rhs.size, k, m + 1)
    mats, vecs = rows_n[subsets], rhs_n[subsets]
    regular = np.abs(np.linalg.det(mats)) > 1e-12
    verts = np.linalg.solve(mats[regular], vecs[regular][..., None])[..., 0]
    ok = np.all(verts @ rows_n.T <= rhs_n + 1e-10, axis=1)
    if not np.any(ok):
        raise _empty(c)
    verts = verts[ok]
    best = int(np.argmin(verts[:, -1]))
    return float(verts[best, -1]), verts[best, :m]


def _min_violation_lp(
    c: Constraints, rows_n: NDArray[np.float64], rhs_n: NDArray[np.float64]
) -> tuple[float, NDArray[np.float64]]:
    """The phase one by the active-set LP, from the hard set's point nearest the box centre."""
    from .lp import active_set_lp

    m = c.hard_A.shape[1]
    centre = 0.5 * (c.u_min + c.u_max)
    u0 = solve_qp(np.eye(m), centre, c.hard_A, c.hard_b) if c.hard_b.size else centre
    if u0 is None:
        raise _empty(c)
    u0 = _into_box(u0, c)
    t0 = float(np.max(c.safety_A @ u0 - c.safety_b))
    t0 += 1e-12 * (1.0 + abs(t0))  # strictly inside the safety rows' slack
    objective = np.r_[np.zeros(m), 1.0]
    res = active_set_lp(rows_n, rhs_n, objective, np.r_[u0, t0])
    return float(res.z[-1]), res.z[:m]


def is_far(
    u_ref: NDArray[np.float64], u_min: NDArray[np.float64], u_max: NDArray[np.float64]
) -> bool:
    """True when u_ref lies more than :data:`FAR_FIELD` box widths from the box centre."""
    width = float(np.max(np.maximum(u_max - u_min, np.maximum(np.abs(u_max), np.abs(u_min)))))
    return bool(np.any(np.abs(u_ref - 0.5 * (u_min + u_max)) > FAR_FIELD * width))


def project(q: NDArray[np.float64], u_ref: NDArray[np.float64], c: Constraints) -> Projection:
    """The filter's decision for one problem (see the module docstring)."""
    a = np.vstack([c.safety_A, c.hard_A])
    b = np.concatenate([c.safety_b, c.hard_b])
    with np.errstate(over="ignore", invalid="ignore"):  # a huge u_ref may overflow a @ u_ref
        inside = b.size == 0 or bool(np.all(a @ u_ref <= b))
    if inside:
        return Projection(np.array(u_ref, dtype=float), "passthrough", 0.0)
    if is_far(u_ref, c.u_min, c.u_max):
        from .qp_exact import solve_qp_exact

        qp = exact = solve_qp_exact
    else:
        qp, exact = solve_qp, enumerate_qp
    u = qp(q, u_ref, a, b)
    if u is not None:
        return Projection(_into_box(u, c), "projected", 0.0)
    if c.safety_b.size == 0:  # the control set's own rows are inconsistent
        raise _empty(c)
    t_star, u_vertex = min_violation(c)
    scale = _row_scale(c, t_star)
    u = None
    for widen in (1.0, 1e2, 1e4):  # the relaxed rows are tight at t*: allow round-off
        relaxed = np.concatenate(
            [c.safety_b + max(t_star, 0.0) + widen * RELAX_TOL * scale, c.hard_b]
        )
        u = qp(q, u_ref, a, relaxed)
        if u is None:
            u = exact(q, u_ref, a, relaxed)
        if u is not None:
            break
    if u is None:  # not seen in testing; the vertex attains t* but may not be the closest
        log.warning("least-violating QP failed at t*=%.3g; using the phase-one vertex", t_star)
        u = u_vertex
    u = _into_box(u, c)
    if t_star <= INFEASIBLE_TOL * scale:
        return Projection(u, "projected", 0.0)
    return Projection(u, "infeasible", t_star)


def _empty(c: Constraints) -> EmptyControlSetError:
    return EmptyControlSetError(
        "no control satisfies the control bounds together with the state-dependent "
        f"input constraints (hard rows A u <= b with A={c.hard_A.tolist()}, "
        f"b={c.hard_b.tolist()}); the state is outside what the system allows, e.g. a "
        "velocity beyond v_max + dt * u_max."
    )


def _row_scale(c: Constraints, t_star: float) -> float:
    """The size of the safety rows' numbers, for tolerances relative to them."""
    u_big = float(np.max(np.maximum(np.abs(c.u_min), np.abs(c.u_max))))
    rows = np.abs(c.safety_b) + np.abs(c.safety_A).sum(axis=1) * u_big
    return 1.0 + abs(t_star) + float(rows.max())


def _into_box(u: NDArray[np.float64], c: Constraints) -> NDArray[np.float64]:
    """Remove round-off outside the control box."""
    return np.clip(u, c.u_min, c.u_max)
