"""The projection QP by Goldfarb and Idnani's dual active-set method, with its certificates.

The problem, on rows scaled to unit norm and written ``n_i u >= rhs_i``::

    minimize (u - u_ref)^T Q (u - u_ref)   subject to   n_i u >= rhs_i

With ``Q = L L^T`` and ``w = L^T u`` it is the Euclidean projection of ``L^T u_ref`` onto
the rows ``g_i w >= rhs_i`` with ``g_i = L^{-1} n_i``. The method starts at the
unconstrained optimum and adds the most violated row; on the way it may drop an active
row whose multiplier would turn negative. The active rows stay linearly independent and
are orthonormalised afresh at each step (QR), so nearly parallel rows cost accuracy in
their multipliers only, not in the projection's direction. It ends in one of two ways,
and either end carries a certificate that :func:`check_kkt` or :func:`check_farkas`
checks before anything is reported:

- the optimum: ``u``, its active rows and multipliers ``lam >= 0`` with
  ``Q (u - u_ref) = sum_j lam_j n_j`` (KKT);
- inconsistency: the violated row ``n_p`` is a nonnegative combination of the active
  rows, read from the dual as a Farkas vector ``y >= 0`` with ``sum_i y_i n_i ~ 0`` and
  ``sum_i y_i rhs_i > 0``.

Worst case: each step adds or drops one row, at most ``10 (rows + m) + 50`` steps (a run
out of steps is a :class:`~safefilter.errors.SolverError`), each ``O(rows m + m^3)``; in
practice the number of steps is a small multiple of the active rows at the optimum
(at most m), so the cost grows linearly in the rows. ``csrc/sf_filter.c`` runs the same
steps in C.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FEAS_TOL = 1e-12
"""Violation (of a unit-norm row) below which a row counts as met."""
DEPENDENT_TOL = 1e-10
"""A row whose component outside the active rows' span is below this share of its
squared norm counts as dependent on them (no primal step along it)."""
KKT_TOL = 1e-9
"""Relative tolerance of both certificates: feasibility and complementarity relative to
``1 + |u|``, stationarity relative to ``|Q (u - u_ref)| + sum lam``."""
EPS = float(np.finfo(np.float64).eps)
"""Machine epsilon of double precision (C's DBL_EPSILON)."""


@dataclass(frozen=True)
class GIResult:
    """How the method ended. ``u`` is the optimum when ``optimal``; otherwise ``farkas``
    holds the dual ray (one weight per row, zero off the rows involved)."""

    optimal: bool
    u: NDArray[np.float64]
    active: list[int]
    lam: NDArray[np.float64]
    farkas: NDArray[np.float64] | None
    steps: int
    exhausted: bool = False


def goldfarb_idnani(
    q: NDArray[np.float64],
    u_ref: NDArray[np.float64],
    n: NDArray[np.float64],
    rhs: NDArray[np.float64],
) -> GIResult:
    """Run the method on unit-norm rows ``n u >= rhs`` (see the module docstring)."""
    m = u_ref.size
    chol = np.linalg.cholesky(q)
    g = np.linalg.solve(chol, n.T).T if n.size else n.reshape(0, m)  # rows L^{-1} n_i
    w = chol.T @ u_ref
    active: list[int] = []
    lam = np.zeros(0)
    limit = 10 * (len(rhs) + m) + 50
    steps = 0

    def result(
        optimal: bool, farkas: NDArray[np.float64] | None = None, exhausted: bool = False
    ) -> GIResult:
        u = np.linalg.solve(chol.T, w)
        return GIResult(optimal, u, list(active), lam.copy(), farkas, steps, exhausted)

    while steps < limit:
        slack = g @ w - rhs
        slack[active] = np.inf
        if slack.size == 0:
            return result(True)
        p = int(np.argmin(slack))
        if slack[p] >= -FEAS_TOL:
            return result(True)
        g_p, lam_p = g[p], 0.0
        while steps < limit:
            steps += 1
            if active:
                q1, r_mat = np.linalg.qr(g[active].T)  # g_A = q1 r_mat
                coef = q1.T @ g_p
                z = g_p - q1 @ coef
                z -= q1 @ (q1.T @ z)  # orthogonalise twice
                r = np.linalg.solve(r_mat, coef)
            else:
                z, r = g_p.copy(), np.zeros(0)
            t1, drop = np.inf, -1
            r_tol = 1e-12 * max(1.0, float(np.max(np.abs(r), initial=0.0)))
            for j, rj in enumerate(r):
                if rj > r_tol and lam[j] / rj < t1:
                    t1, drop = lam[j] / rj, j
            zz = float(z @ z)
            t2 = np.inf
            if len(active) < m and zz > DEPENDENT_TOL * float(g_p @ g_p):
                t2 = -(float(g_p @ w) - rhs[p]) / zz
            if not np.isfinite(t1) and not np.isfinite(t2):
                y = np.zeros(len(rhs))
                y[p] = 1.0
                y[active] = -r
                return result(False, y)
            t = min(t1, t2)
            if np.isfinite(t2):
                w = w + t * z
            lam = lam - t * r
            lam_p += t
            if t2 <= t1:
                active.append(p)
                lam = np.append(lam, lam_p)
                break
            del active[drop]
            lam = np.delete(lam, drop)
    return result(False, exhausted=True)


def check_kkt(
    q: NDArray[np.float64],
    u_ref: NDArray[np.float64],
    n: NDArray[np.float64],
    rhs: NDArray[np.float64],
    res: GIResult,
) -> bool:
    """The optimality certificate: every row met, the active rows tight, ``lam >= 0`` and
    ``Q (u - u_ref) = sum_j lam_j n_j``, each to :data:`KKT_TOL` (relative). Stationarity
    is also allowed the rounding floor of forming ``Q (u - u_ref)`` (:func:`rounding_floor`):
    when ``u`` is within rounding of ``u_ref`` (a reference a hair outside the control set),
    the gradient is itself rounding, and a relative test would fail any answer."""
    u, active, lam = res.u, res.active, res.lam
    size = 1.0 + float(np.max(np.abs(u), initial=0.0))
    if rhs.size and float(np.min(n @ u - rhs)) < -KKT_TOL * size:
        return False
    if active and float(np.max(np.abs(n[active] @ u - rhs[active]))) > KKT_TOL * size:
        return False
    grad = q @ (u - u_ref)
    scale = float(np.linalg.norm(grad)) + float(np.abs(lam).sum())
    if lam.size and float(lam.min()) < -KKT_TOL * scale:
        return False
    resid = grad - n[active].T @ lam if active else grad
    floor = rounding_floor(q, u, u_ref)
    return bool(float(np.linalg.norm(resid)) <= KKT_TOL * scale + floor + 1e-300)


def rounding_floor(
    q: NDArray[np.float64], u: NDArray[np.float64], u_ref: NDArray[np.float64]
) -> float:
    """A bound on the rounding error of ``Q (u - u_ref)`` in double precision (16 ulps of
    the operands times the metric's largest row sum; the C code's sf_kkt uses the same)."""
    size = float(np.max(np.abs(u), initial=0.0)) + float(np.max(np.abs(u_ref), initial=0.0))
    return 16.0 * EPS * float(np.max(np.abs(q).sum(axis=1), initial=0.0)) * size


def check_farkas(
    n: NDArray[np.float64],
    rhs: NDArray[np.float64],
    y: NDArray[np.float64],
    u_bound: NDArray[np.float64] | None,
) -> bool:
    """The inconsistency certificate: with ``y >= 0`` (tiny negatives cut off) and
    ``w = sum_i y_i n_i``, every ``u`` meeting the rows has ``w u >= y rhs``; when every
    such ``u`` lies in ``|u_j| <= u_bound_j`` (the control box is among the rows), no
    ``u`` does if ``y rhs > sum_j |w_j| u_bound_j``, by a margin of :data:`KKT_TOL`."""
    y = np.maximum(y, 0.0)
    w = y @ n
    if u_bound is None:
        reach = 0.0 if not w.any() else np.inf
    else:  # |w_j| u_bound_j, 0 where w_j is 0 (an unbounded control it does not involve)
        used = w != 0.0
        reach = float(np.abs(w[used]) @ u_bound[used])
    size = float(y @ (1.0 + np.abs(rhs)))
    return bool(float(y @ rhs) - reach > KKT_TOL * size)
