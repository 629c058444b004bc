"""The projection QP, the exact phase-one decision, and the least-violating control.

Every filter ends in the same problem: with the safety rows ``S u <= s`` and the hard
rows ``H u <= h`` (the control box and the state-dependent input constraints)::

    minimize    (u - u_ref)^T Q (u - u_ref)
    subject to  S u <= s,  H u <= h

The QP is solved with the Goldfarb-Idnani dual active-set method, which starts at
``u_ref`` and adds violated rows one at a time; it either reaches the exact optimum or
produces a certificate that the rows are inconsistent. When they are, the phase-one
linear program::

    t* = minimize_{u, t} t   subject to  S u - t <= s,  H u <= h

is solved exactly by enumerating its vertices, and the least-violating control is the
point of ``{S u <= s + t*, H u <= h}`` closest to ``u_ref``. Safety rows are never
loosened without the result saying so.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import NDArray

from .errors import EmptyControlSetError, SolverError
from .result import Status

FEAS_TOL = 1e-12
"""Violation (of a row scaled to unit norm) below which a row counts as met."""
INFEASIBLE_TOL = 1e-12
"""Phase-one optimum above which the problem is reported infeasible."""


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
    """Minimize ``(u - u_ref)^T Q (u - u_ref)`` s.t. ``a u <= b``; None if infeasible.

    Goldfarb-Idnani dual active set on rows scaled to unit norm. ``Q`` must be
    symmetric positive definite.
    """
    rows = _normalized(a, b)
    if rows is None:
        return None
    n, rhs = -rows[0], -rows[1]  # n_i . u >= rhs_i
    q_inv = np.linalg.inv(q)
    u = np.array(u_ref, dtype=float)
    active: list[int] = []
    lam: list[float] = []
    max_iter = 10 * (len(rhs) + u.size) + 50
    for _ in range(max_iter):
        slack = n @ u - rhs
        slack[active] = np.inf
        if slack.size == 0:
            return u
        p = int(np.argmin(slack))
        if slack[p] >= -FEAS_TOL:
            return u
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
    raise SolverError(
        f"the QP did not converge in {max_iter} active-set steps (degenerate constraints?); "
        "please report this with the state and obstacles that caused it."
    )


@lru_cache(maxsize=256)
def _vertex_subsets(n_rows: int, n_safety: int, size: int) -> NDArray[np.intp]:
    subsets = [c for c in itertools.combinations(range(n_rows), size) if c[0] < n_safety]
    return np.array(subsets, dtype=np.intp).reshape(-1, size)


def min_violation(c: Constraints) -> tuple[float, NDArray[np.float64]]:
    """Solve the phase-one LP exactly: ``t* = min_{u in U} max_i (S_i u - s_i)``.

    Returns ``(t*, u*)`` for a vertex ``u*`` attaining it. The LP in (u, t) has its
    optimum at a vertex where m + 1 rows are tight, at least one a safety row; every
    such vertex is computed and the best feasible one kept.

    Raises:
        EmptyControlSetError: the hard rows alone admit no control.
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
    subsets = _vertex_subsets(rhs.size, k, m + 1)
    mats, vecs = rows_n[subsets], rhs_n[subsets]
    regular = np.abs(np.linalg.det(mats)) > 1e-12
    verts = np.linalg.solve(mats[regular], vecs[regular][..., None])[..., 0]
    ok = np.all(verts @ rows_n.T <= rhs_n + 1e-10, axis=1)
    if not np.any(ok):
        raise EmptyControlSetError(
            "no control satisfies the control bounds together with the state-dependent "
            f"input constraints (hard rows A u <= b with A={c.hard_A.tolist()}, "
            f"b={c.hard_b.tolist()}); the state is outside what the system allows, e.g. a "
            "velocity beyond v_max + dt * u_max."
        )
    verts = verts[ok]
    best = int(np.argmin(verts[:, -1]))
    return float(verts[best, -1]), verts[best, :m]


def project(q: NDArray[np.float64], u_ref: NDArray[np.float64], c: Constraints) -> Projection:
    """The filter's decision for one problem (see the module docstring)."""
    a = np.vstack([c.safety_A, c.hard_A])
    b = np.concatenate([c.safety_b, c.hard_b])
    if b.size == 0 or np.all(a @ u_ref <= b):
        return Projection(np.array(u_ref, dtype=float), "passthrough", 0.0)
    u = solve_qp(q, u_ref, a, b)
    if u is not None:
        return Projection(_into_box(u, c), "projected", 0.0)
    if c.safety_b.size == 0:
        min_violation(c)  # raises EmptyControlSetError with the hard rows
        raise SolverError("the control set is non-empty but the QP reported it infeasible.")
    t_star, u_vertex = min_violation(c)
    margin = FEAS_TOL * (1.0 + abs(t_star))
    relaxed = np.concatenate([c.safety_b + max(t_star, 0.0) + margin, c.hard_b])
    u = solve_qp(q, u_ref, a, relaxed)
    if u is None:
        u = u_vertex
    u = _into_box(u, c)
    if t_star <= INFEASIBLE_TOL:
        return Projection(u, "projected", 0.0)
    return Projection(u, "infeasible", t_star)


def _into_box(u: NDArray[np.float64], c: Constraints) -> NDArray[np.float64]:
    """Remove round-off outside the control box."""
    return np.clip(u, c.u_min, c.u_max)
