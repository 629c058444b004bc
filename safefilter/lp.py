"""The phase-one LP by a primal active-set method, in polynomial time, with its certificate.

The problem (:func:`safefilter.qp.min_violation`) in ``z = (u, t)``::

    minimize t   subject to   S u - t <= s,  H u <= h

Vertex enumeration (the exact method for a few rows) tries C(n, m + 1) vertices, which
explodes with the rows: 4 controls and 32 obstacles are 0.3 million, 6 controls and 64
obstacles 1.3 billion. The active-set method here walks from a feasible point to the
optimum along edges, adding one blocking row at a time and dropping one row with a
negative multiplier at a vertex (Bland's rule, the lowest index, so it cannot cycle);
each step costs O(n d + d^3) for n rows in d = m + 1 unknowns. Worst case: the walk is
finite (Bland's rule visits no vertex twice) and is cut off at ``max_steps``, by default
``20 (n + d) + 50``, with a :class:`~safefilter.errors.SolverError`; in practice it takes
about d to 3 d steps (at most 24 steps, LP and QP together, over 2,000 random scenes at 4
controls and 64 obstacles), so the cost grows linearly in the rows. ``csrc/sf_filter.c``
runs the same steps in C.

Its answer is reported only with a certificate that checks: the point is feasible, the
rows it is tight on carry multipliers ``lam >= 0`` with ``sum lam_i a_i = -c``
(stationarity), and the duality gap ``c z + lam b`` is zero, each to :data:`CERT_TOL`
relative to the rows' size. A certificate that does not check raises
:class:`~safefilter.errors.SolverError`; nothing is reported silently.

The start is the hard set's point nearest the box centre (the Goldfarb-Idnani QP of
:mod:`safefilter.qp`, itself polynomial), with ``t`` the largest safety violation there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import SolverError

CERT_TOL = 1e-9
"""Relative tolerance of the optimality certificate (feasibility, stationarity, gap)."""
STEP_TOL = 1e-12
"""Ratios and multipliers within this (relative) of zero count as zero."""
UNIQUE_TOL = 1e-9
"""A multiplier above this share of their sum counts as strictly positive (for
:attr:`LPResult.unique`)."""


@dataclass(frozen=True)
class LPResult:
    """The optimum ``z`` of ``min c z s.t. A z <= b``, the rows it is tight on, their
    multipliers (the certificate) and the active-set steps taken."""

    z: NDArray[np.float64]
    active: list[int]
    lam: NDArray[np.float64]
    steps: int

    @property
    def unique(self) -> bool:
        """True when ``z`` is the only optimum: ``d`` independent tight rows, every
        multiplier above :data:`UNIQUE_TOL` of their sum (then every feasible direction
        from ``z`` raises the objective)."""
        d = self.z.size
        lam = self.lam
        return len(self.active) == d and bool(lam.min() > UNIQUE_TOL * (1.0 + lam.sum()))


def active_set_lp(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    c: NDArray[np.float64],
    z0: NDArray[np.float64],
    max_steps: int | None = None,
) -> LPResult:
    """Minimize ``c z`` subject to ``a z <= b`` from the feasible point ``z0``.

    The rows must be scaled (unit norm) and the optimum finite. Raises
    :class:`~safefilter.errors.SolverError` when ``z0`` is infeasible, the problem is
    unbounded, the steps run out or the final certificate does not check.
    """
    n, d = a.shape
    z = np.array(z0, dtype=float)
    scale = 1.0 + float(np.max(np.abs(b), initial=0.0)) + float(np.max(np.abs(z)))
    start_violation = float(np.max(a @ z - b)) if n else 0.0
    if start_violation > CERT_TOL * scale:
        raise SolverError(f"active-set LP: the start point violates a row by {start_violation:.3g}")
    limit = max_steps if max_steps is not None else 20 * (n + d) + 50
    work: list[int] = []  # independent rows tight at z
    room = b - a @ z  # kept up to date along the steps (the certificate recomputes it)
    for steps in range(1, limit + 1):
        if work:
            aw = a[work]
            q, _ = np.linalg.qr(aw.T, mode="complete")  # columns k: span(aw), then null space
            null = q[:, len(work) :]
        else:
            null = np.eye(d)
        if null.shape[1]:  # move within the null space, downhill in c
            p = -null @ (null.T @ c)
            if np.linalg.norm(p) > STEP_TOL * (1.0 + np.linalg.norm(c)):
                z, work = _ratio_step(a, room, z, p, work)
                continue
        # a vertex of the working set (or c in the span of its rows): read the multipliers
        aw = a[work]
        lam, *_ = np.linalg.lstsq(aw.T, -c, rcond=None)
        negative = [i for i, v in enumerate(lam) if v < -STEP_TOL * (1.0 + np.abs(lam).max())]
        if not negative:
            return _certified(a, b, c, z, work, lam, steps, scale)
        drop = min(negative, key=lambda i: work[i])  # Bland: the lowest row index
        rest = [w for i, w in enumerate(work) if i != drop]
        # the direction that keeps the other rows tight and leaves the dropped one
        sol, *_ = np.linalg.lstsq(aw, -np.eye(len(work))[drop], rcond=None)
        z, work = _ratio_step(a, room, z, sol, rest)
    raise SolverError(f"active-set LP: no optimum after {limit} steps ({n} rows, {d} unknowns)")


def _ratio_step(a, room, z, p, work):  # type: ignore[no-untyped-def]
    """Step from z along p to the first row that blocks it; that row joins the work set.
    ``room`` (``b - a z``) is updated in place."""
    ap = a @ p
    blocking = np.flatnonzero(ap > STEP_TOL * np.linalg.norm(p))
    blocking = blocking[~np.isin(blocking, work)]
    if blocking.size == 0:
        raise SolverError("active-set LP: the problem is unbounded in the search direction")
    ratios = np.maximum(room[blocking], 0.0) / ap[blocking]
    best = ratios.min()
    tie = blocking[ratios <= best + STEP_TOL * (1.0 + best)]
    enter = int(tie.min())  # Bland: the lowest row index among ties
    z = z + best * p
    room -= best * ap
    return z, [*work, enter]


def _certified(a, b, c, z, work, lam, steps, scale) -> LPResult:  # type: ignore[no-untyped-def]
    lam = np.asarray(lam, dtype=float)
    size = scale + float(np.abs(lam).sum())
    viol = float(np.max(a @ z - b)) if len(b) else 0.0
    station = float(np.linalg.norm(c + a[work].T @ lam)) if work else float(np.linalg.norm(c))
    gap = abs(float(c @ z + lam @ b[work])) if work else abs(float(c @ z))
    if (
        viol > CERT_TOL * size
        or station > CERT_TOL * size
        or gap > CERT_TOL * size
        or (lam.size and lam.min() < -CERT_TOL * size)
    ):
        raise SolverError(
            f"active-set LP: the certificate does not check (violation {viol:.3g}, "
            f"stationarity {station:.3g}, gap {gap:.3g}, least multiplier "
            f"{lam.min() if lam.size else 0.0:.3g}); please report the problem"
        )
    return LPResult(z, list(work), lam, steps)
