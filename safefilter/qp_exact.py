"""The projection QP in exact rational arithmetic, for a u_ref far outside the control box.

In floating point the active-set method moves from ``u_ref`` to the answer in steps as
long as ``|u_ref|``; with ``|u_ref| = 1e8`` its rounding already exceeds the control
box's own scale, and near 1e16 it can claim that a nonempty set is empty. Such a u_ref
(further than :data:`safefilter.qp.FAR_FIELD` box widths from the box) is solved here
instead, by the same Goldfarb-Idnani method on the same rows but with every number a
:class:`fractions.Fraction` (floats convert exactly), so the answer is the exact
projection of the given u_ref, rounded once. It is slow (milliseconds) and only taken
for such inputs.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from numpy.typing import NDArray

from .errors import SolverError

Vec = list[Fraction]
Mat = list[list[Fraction]]


def _solve(a: Mat, b: Vec) -> Vec | None:
    """Solve ``a x = b`` exactly (Gauss-Jordan); None when ``a`` is singular."""
    n = len(b)
    m = [row[:] + [b[i]] for i, row in enumerate(a)]
    for c in range(n):
        piv = next((r for r in range(c, n) if m[r][c] != 0), None)
        if piv is None:
            return None
        m[c], m[piv] = m[piv], m[c]
        inv = 1 / m[c][c]
        m[c] = [v * inv for v in m[c]]
        for r in range(n):
            if r != c and m[r][c] != 0:
                f = m[r][c]
                m[r] = [vr - f * vc for vr, vc in zip(m[r], m[c], strict=True)]
    return [m[i][n] for i in range(n)]


def _inverse(q: Mat) -> Mat:
    n = len(q)
    cols = []
    for j in range(n):
        col = _solve(q, [Fraction(int(i == j)) for i in range(n)])
        if col is None:
            raise ValueError("the QP metric Q is singular; it must be positive definite.")
        cols.append(col)
    return [[cols[j][i] for j in range(n)] for i in range(n)]


def _dot(a: Vec, b: Vec) -> Fraction:
    return sum((x * y for x, y in zip(a, b, strict=True)), Fraction(0))


def _matvec(q: Mat, v: Vec) -> Vec:
    return [_dot(row, v) for row in q]


def solve_qp_exact(
    q: NDArray[np.float64],
    u_ref: NDArray[np.float64],
    a: NDArray[np.float64],
    b: NDArray[np.float64],
) -> NDArray[np.float64] | None:
    """Minimize ``(u - u_ref)^T Q (u - u_ref)`` s.t. ``a u <= b`` exactly; None if inconsistent.

    Goldfarb-Idnani's dual active-set method (as in :func:`safefilter.qp.solve_qp`) with
    exact arithmetic: rows ``n_i u >= rhs_i`` with ``n = -a``, ``rhs = -b``. It ends
    with a KKT point (unique: Q is positive definite) or with a row that is a
    nonnegative combination of the active rows, which certifies inconsistency.
    """
    m = u_ref.size
    qf = [[Fraction(float(v)) for v in row] for row in np.asarray(q, dtype=float)]
    qi = _inverse(qf)
    n = [[-Fraction(float(v)) for v in row] for row in np.asarray(a, dtype=float).reshape(-1, m)]
    rhs = [-Fraction(float(v)) for v in np.asarray(b, dtype=float).reshape(-1)]
    u = [Fraction(float(v)) for v in u_ref]
    active: list[int] = []
    lam: list[Fraction] = []
    for _ in range(10 * (len(rhs) + m) + 50):
        slack = [(i, _dot(n[i], u) - rhs[i]) for i in range(len(rhs)) if i not in active]
        if not slack:
            break
        p, s_p = min(slack, key=lambda t: t[1])
        if s_p >= 0:
            break
        n_p, lam_p = n[p], Fraction(0)
        while True:
            qn = _matvec(qi, n_p)
            if active:
                qna = [_matvec(qi, n[j]) for j in active]
                r = _solve(
                    [[_dot(n[j], v) for v in qna] for j in active], [_dot(n[j], qn) for j in active]
                )
                assert r is not None  # the active rows stay independent
                v = [n_p[i] - sum(n[j][i] * r[t] for t, j in enumerate(active)) for i in range(m)]
                z = _matvec(qi, v)
            else:
                r, z = [], qn
            drop, t1 = -1, None
            for j, rj in enumerate(r):
                if rj > 0 and (t1 is None or lam[j] / rj < t1):
                    t1, drop = lam[j] / rj, j
            zn = _dot(z, n_p)
            t2 = -(_dot(n_p, u) - rhs[p]) / zn if zn > 0 else None
            if t1 is None and t2 is None:
                return None  # n_p is a nonnegative combination of active rows
            t: Fraction = t1 if t2 is None or (t1 is not None and t1 < t2) else t2  # type: ignore[assignment]
            if t2 is not None:
                u = [ui + t * zi for ui, zi in zip(u, z, strict=True)]
            lam = [lj - t * rj for lj, rj in zip(lam, r, strict=True)]
            lam_p += t
            if t2 is not None and (t1 is None or t2 <= t1):
                active.append(p)
                lam.append(lam_p)
                break
            del active[drop], lam[drop]
    else:  # pragma: no cover - exact GI is finite; kept so a bug cannot loop forever
        raise SolverError("the exact active-set QP did not terminate; please report it.")
    return np.array([float(v) for v in u])
