"""The projection QP, the phase-one decision, and the least-violating control.

Every filter ends in the same problem: with the safety rows ``S u <= s`` and the hard
rows ``H u <= h`` (the control box and the state-dependent input constraints)::

    minimize    (u - u_ref)^T Q (u - u_ref)
    subject to  S u <= s,  H u <= h

It is solved by Goldfarb and Idnani's dual active-set method (:mod:`safefilter.gi`),
which ends either at the optimum, reported only once its KKT certificate checks, or with
a Farkas vector from the dual that the rows are inconsistent. Then the phase-one linear
program::

    t* = minimize_{u, t} t   subject to  S u - t <= s,  H u <= h

is solved by the primal active-set method of :mod:`safefilter.lp`, its optimality
certificate checked, and the least-violating control is the point of
``{S u <= s + t*, H u <= h}`` closest to ``u_ref``: the LP's vertex where its
multipliers show it is the only point of that set, else the same QP again. Both methods are
polynomial: the cost grows linearly in the rows for a fixed number of controls (worst
cases in their modules). A certificate that does not check raises
:class:`~safefilter.errors.SolverError`; nothing is reported without one, and safety
rows are never loosened without the result saying so.

Every finite ``u_ref`` gets the exact projection: one further than :data:`FAR_FIELD`
box widths from the control box's centre is solved in exact rational arithmetic
(:mod:`safefilter.qp_exact`), where double rounding would otherwise show.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from .errors import EmptyControlSetError, SolverError
from .gi import FEAS_TOL, KKT_TOL, check_farkas, check_kkt, goldfarb_idnani
from .result import Status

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
        """All control-set rows: the box's finite sides (``u_j <= u_max_j`` for each
        control, then ``-u_j <= -u_min_j``), then the input constraints."""
        eye = np.eye(self.u_min.size)
        return np.vstack([eye[self._upper], -eye[self._lower], self.input_A])

    @cached_property
    def hard_b(self) -> NDArray[np.float64]:
        """Right-hand sides of :attr:`hard_A`."""
        return np.concatenate([self.u_max[self._upper], -self.u_min[self._lower], self.input_b])

    @property
    def _upper(self) -> NDArray[np.bool_]:
        return np.isfinite(self.u_max)

    @property
    def _lower(self) -> NDArray[np.bool_]:
        return np.isfinite(self.u_min)

    @property
    def bounded(self) -> bool:
        """Whether every control has both bounds (the control box is a box)."""
        return bool(self._upper.all() and self._lower.all())

    def box_rows(self) -> list[tuple[str, int]]:
        """What each of the box's rows in :attr:`hard_A` bounds: ("u_max", j) or
        ("u_min", j)."""
        return [("u_max", int(j)) for j in np.flatnonzero(self._upper)] + [
            ("u_min", int(j)) for j in np.flatnonzero(self._lower)
        ]

    @property
    def centre(self) -> NDArray[np.float64]:
        """The box's centre; a finite bound where the other is infinite, 0 where both are."""
        lo, hi = self.u_min, self.u_max
        with np.errstate(invalid="ignore"):
            mid = 0.5 * (lo + hi)
        return np.where(
            np.isfinite(mid), mid, np.where(np.isfinite(lo), lo, np.where(np.isfinite(hi), hi, 0.0))
        )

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
    steps: int = 0
    """Solver steps taken: Goldfarb-Idnani's (each adds or drops a row) and the LP's."""


def _normalized(a: NDArray[np.float64], b: NDArray[np.float64]):  # type: ignore[no-untyped-def]
    norms = np.linalg.norm(a, axis=1)
    keep = norms > 1e-300
    if np.any(~keep & (b < -FEAS_TOL)):
        return None  # a row 0 <= b < 0: no u can meet it
    a, b, norms = a[keep], b[keep], norms[keep]
    return a / norms[:, None], b / norms


@dataclass(frozen=True)
class QPSolve:
    """One run of :func:`solve_qp_steps`: the optimum, or None where the method claimed
    the rows inconsistent (``certified``: its Farkas vector checked)."""

    u: NDArray[np.float64] | None
    certified: bool
    steps: int


def solve_qp_steps(
    q: NDArray[np.float64],
    u_ref: NDArray[np.float64],
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    u_bound: NDArray[np.float64] | None = None,
) -> QPSolve:
    """Minimize ``(u - u_ref)^T Q (u - u_ref)`` s.t. ``a u <= b`` by :mod:`safefilter.gi`.

    ``u_bound`` bounds ``|u|`` on the rows (the control box, when it is among them), for
    the Farkas check. ``Q`` must be symmetric positive definite.

    Raises:
        SolverError: the method ran out of steps, or its optimum's KKT certificate does
            not check.
    """
    u_ref = np.asarray(u_ref, dtype=float)
    rows = _normalized(a, b)
    if rows is None:
        return QPSolve(None, True, 0)  # a zero row 0 <= b < 0
    n, rhs = -rows[0], -rows[1]  # n_i . u >= rhs_i
    m = u_ref.size
    res = goldfarb_idnani(q, u_ref, n.reshape(-1, m), rhs)
    if res.exhausted:
        raise SolverError(
            f"the active-set QP took {res.steps} steps without an answer ({rhs.size} rows, "
            f"{m} controls); please report the problem."
        )
    if not res.optimal:
        assert res.farkas is not None
        return QPSolve(None, check_farkas(n, rhs, res.farkas, u_bound), res.steps)
    if not check_kkt(q, u_ref, n, rhs, res):
        raise SolverError(
            f"the active-set QP's answer u={res.u.tolist()} fails its KKT check "
            f"(tolerance {KKT_TOL:g}; {rhs.size} rows, active {res.active}, multipliers "
            f"{res.lam.tolist()}); please report the problem."
        )
    return QPSolve(res.u, False, res.steps)


def solve_qp(
    q: NDArray[np.float64],
    u_ref: NDArray[np.float64],
    a: NDArray[np.float64],
    b: NDArray[np.float64],
) -> NDArray[np.float64] | None:
    """The projection ``u`` of :func:`solve_qp_steps`; None where the rows are inconsistent."""
    return solve_qp_steps(q, u_ref, a, b).u


def min_violation(c: Constraints) -> tuple[float, NDArray[np.float64]]:
    """Solve the phase-one LP: ``t* = min_{u in U} max_i (S_i u - s_i)``.

    Returns ``(t*, u*)``. The primal active-set method of :mod:`safefilter.lp` walks
    from the hard set's point nearest the box centre to a vertex attaining ``t*``, and
    its optimality certificate is checked (worst case in :mod:`safefilter.lp`).

    Raises:
        EmptyControlSetError: the hard rows alone admit no control (Farkas-certified).
        SolverError: a certificate does not check.
    """
    t_star, u_star, _, _ = min_violation_steps(c)
    return t_star, u_star


def min_violation_steps(c: Constraints) -> tuple[float, NDArray[np.float64], bool, int]:
    """:func:`min_violation`, whether ``u*`` is the only control attaining ``t*``
    (:attr:`safefilter.lp.LPResult.unique`), and the solver steps taken (Goldfarb-Idnani's
    and the LP's)."""
    res, steps, _ = _phase_one(c)
    m = c.hard_A.shape[1]
    return float(res.z[-1]), res.z[:m], res.unique, steps + res.steps


def _phase_one(c: Constraints):  # type: ignore[no-untyped-def]
    """The phase-one LP's certified optimum (:class:`safefilter.lp.LPResult`, over the
    rows normalised, safety rows first, then the hard rows), the steps of its start, and
    the rows' norms."""
    from .lp import active_set_lp

    m = c.hard_A.shape[1]
    k = c.safety_b.size
    if k == 0:
        raise ValueError("min_violation needs at least one safety row")
    rows = np.vstack(
        [
            np.hstack([c.safety_A, -np.ones((k, 1))]),
            np.hstack([c.hard_A, np.zeros((c.hard_b.size, 1))]),
        ]
    )
    rhs = np.concatenate([c.safety_b, c.hard_b])
    norms = np.linalg.norm(rows, axis=1)
    keep = norms > 1e-300
    norms = np.where(keep, norms, 1.0)
    rows_n, rhs_n = rows / norms[:, None], rhs / norms
    start = solve_qp_steps(np.eye(m), c.centre, c.hard_A, c.hard_b, _u_bound(c))
    if start.u is None:
        if start.certified:
            raise _empty(c)
        raise _uncertified_empty(c)
    u0 = _into_box(start.u, c)
    t0 = float(np.max(c.safety_A @ u0 - c.safety_b))
    t0 += 1e-12 * (1.0 + abs(t0))  # strictly inside the safety rows' slack
    objective = np.r_[np.zeros(m), 1.0]
    res = active_set_lp(rows_n, rhs_n, objective, np.r_[u0, t0])
    return res, start.steps, norms


def conflicting_rows(c: Constraints) -> tuple[NDArray[np.int64], NDArray[np.float64]] | None:
    """Rows that alone admit no control, where no control meets every row: their
    positions in ``[safety rows, hard rows]`` (:attr:`Constraints.hard_A`'s order) and
    Farkas multipliers ``y > 0`` over them, with ``y A = 0`` and ``y b = -t* < 0`` (so no
    ``u`` meets ``A u <= b``). None where some control meets every row.

    They are the rows the phase-one LP's certified optimum is tight on with a positive
    multiplier. That optimum is a vertex, so its multipliers are a basic solution of the
    LP's dual: a vertex of the Farkas system's polyhedron, whose support is an
    irreducible infeasible set (Gleeson and Ryan, 1990): dropping any one row leaves rows
    that some control meets. At most ``m + 1`` rows for ``m`` controls."""
    if c.safety_b.size == 0:
        return None
    res, _, norms = _phase_one(c)
    t_star = float(res.z[-1])
    if t_star <= INFEASIBLE_TOL * _row_scale(c, t_star, res.z[:-1]):
        return None
    active, lam = np.asarray(res.active, dtype=np.int64), np.asarray(res.lam, dtype=float)
    keep = lam > 1e-12 * lam.sum()
    rows, y = active[keep], lam[keep] / norms[active[keep]]
    order = np.argsort(rows)
    return rows[order], y[order]


def is_far(
    u_ref: NDArray[np.float64], u_min: NDArray[np.float64], u_max: NDArray[np.float64]
) -> bool:
    """True when u_ref lies more than :data:`FAR_FIELD` box widths from the box centre;
    never for an unbounded box (its projection is solved in doubles, KKT-checked)."""
    if not (np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max))):
        return False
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
    bound = _u_bound(c)
    if is_far(u_ref, c.u_min, c.u_max):
        from .qp_exact import solve_qp_exact

        def qp(b_rows: NDArray[np.float64]) -> QPSolve:
            return QPSolve(solve_qp_exact(q, u_ref, a, b_rows), False, 0)
    else:

        def qp(b_rows: NDArray[np.float64]) -> QPSolve:
            return solve_qp_steps(q, u_ref, a, b_rows, bound)

    first = qp(b)
    steps = first.steps
    if first.u is not None:
        return Projection(_into_box(first.u, c), "projected", 0.0, steps)
    if c.safety_b.size == 0:  # the control set's own rows are inconsistent
        if first.certified:
            raise _empty(c)
        raise _uncertified_empty(c)
    t_star, u_vertex, unique, lp_steps = min_violation_steps(c)
    steps += lp_steps
    scale = _row_scale(c, t_star, u_vertex)
    u = None
    if unique and t_star >= 0.0:  # u* is the only control in the relaxed set: the answer
        u = u_vertex
    for widen in (1.0, 1e2, 1e4) if u is None else ():  # rows tight at t*: allow round-off
        relaxed = np.concatenate(
            [c.safety_b + max(t_star, 0.0) + widen * RELAX_TOL * scale, c.hard_b]
        )
        again = qp(relaxed)
        steps += again.steps
        u = again.u
        if u is not None:
            break
    if u is None:  # not seen in testing: the vertex attains t*, but is it the closest?
        raise SolverError(
            f"the rows relaxed to the phase-one optimum t*={t_star:.17g} (widened by up to "
            f"{1e4 * RELAX_TOL:g} of their size) were claimed inconsistent, though the "
            f"phase-one vertex u={u_vertex.tolist()} meets them; please report the problem."
        )
    u = _into_box(u, c)
    if t_star <= INFEASIBLE_TOL * scale:
        return Projection(u, "projected", 0.0, steps)
    return Projection(u, "infeasible", t_star, steps)


def _u_bound(c: Constraints) -> NDArray[np.float64]:
    """The largest |u_j| in the control box (every feasible u lies in it)."""
    return np.maximum(np.abs(c.u_min), np.abs(c.u_max))


def _empty(c: Constraints) -> EmptyControlSetError:
    return EmptyControlSetError(
        "no control satisfies the control bounds together with the state-dependent "
        f"input constraints (hard rows A u <= b with A={c.hard_A.tolist()}, "
        f"b={c.hard_b.tolist()}); the state is outside what the system allows, e.g. a "
        "velocity beyond v_max + dt * u_max."
    )


def _uncertified_empty(c: Constraints) -> SolverError:
    return SolverError(
        "the active-set QP claimed the control set empty but its Farkas vector does not "
        f"check (hard rows A u <= b with A={c.hard_A.tolist()}, b={c.hard_b.tolist()}); "
        "please report the problem."
    )


def _row_scale(c: Constraints, t_star: float, u: NDArray[np.float64]) -> float:
    """The size of the safety rows' numbers at the controls in play (the box's, or for an
    unbounded box also the phase-one vertex ``u``'s), for tolerances relative to them."""
    bounds = np.abs(np.r_[c.u_min, c.u_max])
    u_big = float(np.max(bounds[np.isfinite(bounds)], initial=0.0))
    if not c.bounded:
        u_big = max(u_big, float(np.max(np.abs(u))), 1.0)
    rows = np.abs(c.safety_b) + np.abs(c.safety_A).sum(axis=1) * u_big
    return 1.0 + abs(t_star) + float(rows.max())


def _into_box(u: NDArray[np.float64], c: Constraints) -> NDArray[np.float64]:
    """Remove round-off outside the control box."""
    return np.clip(u, c.u_min, c.u_max)
