"""Prove or refute that a safety index always admits a safe control, by interval
branch and bound.

The claim, for a box ``region`` of robot and obstacle states and optional side
conditions ``where`` (expressions that must be >= 0 for a state to count)::

    for every (x, o) in the region with phi(x, o) >= 0:
        exists u in U(x):  L_f phi + L_g phi u <= -eta phi

For a box-shaped control set ``U(x) = [ulo(x), uhi(x)]`` the best control is known in
closed form, so the claim is ``margin(x, o) <= 0`` with::

    margin = L_f phi + eta phi + sum_i min(L_g,i ulo_i, L_g,i uhi_i)

U(x) is read from the system exactly: the control box, then every row of the input
constraints ``lower(x) <= A(x) u <= upper(x)``. The structure of ``A`` is decided
symbolically: a row with one structurally nonzero entry, a constant ``c``, bounds that
control (``lower/c <= u_j <= upper/c``, flipped for ``c < 0``; several rows on one control
intersect); a row with none is a condition on x alone (``lower <= 0 <= upper``, else U(x)
is empty there). A row that couples controls, or a coefficient that depends on the
state, makes U(x) a general polytope, which ``certify`` refuses
(:class:`UnsupportedControlSet`) rather than read it wrongly.

Boxes are evaluated with sound interval arithmetic (:mod:`verify.interval`): a box whose
margin is provably <= 0 (or that provably holds no state with phi >= 0, or lies outside
``where``) is done; otherwise its centre is tested in floating point, a violation there
is a counterexample, and else the box is split in two along its widest side.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safefilter import SSA, SafetyIndex
from safefilter.qp import min_violation

from .interval import IntervalFunction


@dataclass(frozen=True)
class Certificate:
    """The outcome of :func:`certify`.

    Attributes:
        status: ``"proved"``, ``"refuted"`` or ``"unknown"`` (budget spent).
        counterexample: ``(x, o)`` where no control in U(x) meets the condition, or None.
        violation: at the counterexample, the margin (how much phi_dot exceeds -eta phi
            with the best control), or ``inf`` if U(x) is empty there.
        undecided: the boxes left when the budget ran out, as (lo, hi) over (x, o).
        boxes: boxes evaluated. proved_fraction: share of the region's volume decided.
        seconds: wall-clock time.
    """

    status: str
    counterexample: tuple[NDArray[np.float64], NDArray[np.float64]] | None
    violation: float
    undecided: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = field(repr=False)
    boxes: int
    proved_fraction: float
    seconds: float


class UnsupportedControlSet(ValueError):
    """U(x) is not a box per control, so the closed-form best control does not apply."""


def _box_control_set(index: SafetyIndex) -> tuple[ca.SX, ca.SX, ca.SX]:
    """``(ulo(x), uhi(x), empty(x))``: per-control bounds from every row, and conditions
    that must be <= 0 for U(x) to be nonempty (from rows that involve no control)."""
    sys = index.system
    m = sys.n_u
    ulo = [ca.SX(float(v)) for v in sys.u_min]
    uhi = [ca.SX(float(v)) for v in sys.u_max]
    empty = [ca.SX(-1.0)]
    if sys.n_input_constraints:
        lower, a, upper = sys.input_constraint_fn(sys.state)
        for r in range(a.size1()):
            entries = [(j, ca.SX(a[r, j])) for j in range(m)]
            cols = [(j, e) for j, e in entries if not e.is_zero()]
            if any(ca.depends_on(e, sys.state) for _, e in cols):
                raise UnsupportedControlSet(
                    f"input constraint row {r} has a state-dependent coefficient "
                    f"(A[{r}] = {a[r, :]}); certify reads U(x) exactly only for constant "
                    "rows that each bound one control. Use falsify for this system."
                )
            values = [(j, float(ca.evalf(e))) for j, e in cols]
            values = [(j, c) for j, c in values if c != 0.0]
            if len(values) > 1:
                raise UnsupportedControlSet(
                    f"input constraint row {r} couples controls {[j for j, _ in values]} "
                    f"(A[{r}] = {a[r, :]}), so U(x) is a general polytope; certify reads "
                    "U(x) exactly only when every row bounds one control "
                    "(lower(x) <= c u_j <= upper(x)). Use falsify for this system."
                )
            if not values:  # 0 in [lower, upper] or no control at all
                empty += [ca.SX(lower[r]), -ca.SX(upper[r])]
                continue
            j, c = values[0]
            lo_r, hi_r = lower[r] / c, upper[r] / c
            if c < 0:
                lo_r, hi_r = hi_r, lo_r
            ulo[j], uhi[j] = ca.fmax(ulo[j], lo_r), ca.fmin(uhi[j], hi_r)
    return ca.vertcat(*ulo), ca.vertcat(*uhi), ca.vertcat(*empty)


def margin_function(index: SafetyIndex, eta: float, where: Sequence[ca.SX] = ()) -> ca.Function:
    """(x, o) -> [phi, margin, gap, where...]; gap > 0 means U(x) is empty."""
    sys, obs = index.system, index.obstacle
    ulo, uhi, empty = _box_control_set(index)
    lg = index.lg.T
    best = sum(ca.fmin(lg[i] * ulo[i], lg[i] * uhi[i]) for i in range(sys.n_u))
    margin = index.lf + eta * index.phi + best
    gap = ca.mmax(ca.vertcat(ulo - uhi, empty))
    outs = [index.phi, margin, gap, *[ca.SX(w) for w in where]]
    return ca.Function("certify_margin", [sys.state, obs.state], [ca.vertcat(*outs)])


def certify(
    index: SafetyIndex,
    x_box: tuple[ArrayLike, ArrayLike],
    o_box: tuple[ArrayLike, ArrayLike],
    eta: float,
    *,
    where: Sequence[ca.SX] = (),
    max_boxes: int = 2_000_000,
    batch: int = 8192,
    progress: Callable[[dict[str, float]], None] | None = None,
    resume_from: Sequence[tuple[ArrayLike, ArrayLike]] | None = None,
) -> Certificate:
    """Decide the claim in the module docstring over ``x_box`` x ``o_box``.

    Args:
        index: the safety index (its system's control set must be box-shaped).
        x_box, o_box: (lo, hi) bounds of the robot and the obstacle state.
        eta: the decay rate of the safety condition.
        where: expressions in the two states; only states where all are >= 0 count
            (e.g. a distance range).
        max_boxes: budget of evaluated boxes; then the result is ``"unknown"``.
        batch: boxes evaluated per vectorised step.
        progress: called after every step with counts (boxes, frontier, decided share).
        resume_from: boxes to search instead of the whole region (a previous run's
            ``undecided``, to resume it); each must lie inside the region.
    """
    start = time.perf_counter()
    fn = margin_function(index, eta, where)
    ifn = IntervalFunction(fn)
    n_x = index.system.n_x
    lo = np.concatenate([np.asarray(x_box[0], float), np.asarray(o_box[0], float)])
    hi = np.concatenate([np.asarray(x_box[1], float), np.asarray(o_box[1], float)])
    if lo.shape != (ifn.n_in,) or hi.shape != lo.shape or np.any(lo > hi):
        raise ValueError(
            f"x_box and o_box must bound {n_x} and {ifn.n_in - n_x} states with lo <= hi; "
            f"got lo={lo.tolist()}, hi={hi.tolist()}."
        )
    scale = np.where(hi > lo, hi - lo, 1.0)
    free = hi > lo
    total = float(np.prod(scale[free])) if free.any() else 1.0
    if not eta >= 0:
        raise ValueError(f"eta must be >= 0; got {eta}.")
    # the confirming LP is the filter's own; SSA needs eta > 0, and 1e-12 phi is far below
    # the LP's 1e-12 decision threshold for the bounded phi of a region
    filt = SSA(index, max(eta, 1e-12))
    stack = [(lo[None, :], hi[None, :])]  # chunks of boxes; the newest is split first
    pending = 1
    decided = 0.0
    if resume_from is not None:
        slo = np.array([np.asarray(b[0], float) for b in resume_from]).reshape(-1, len(lo))
        shi = np.array([np.asarray(b[1], float) for b in resume_from]).reshape(-1, len(lo))
        if np.any(slo < lo) or np.any(shi > hi) or np.any(slo > shi):
            raise ValueError("start boxes must lie inside the region, with lo <= hi.")
        stack, pending = ([(slo, shi)] if len(slo) else []), len(slo)
        volume = np.prod(np.where(free, shi - slo, 1.0), axis=1).sum() if len(slo) else 0.0
        decided = 1.0 - float(volume) / total
    boxes = 0
    while stack and boxes < max_boxes:
        clo, chi = stack.pop()
        take = min(batch, len(clo), max_boxes - boxes)
        blo, bhi = clo[:take], chi[:take]
        if take < len(clo):
            stack.append((clo[take:], chi[take:]))
        pending -= take
        boxes += take
        olo, ohi = ifn(blo, bhi)
        outside = np.any(ohi[:, 3:] < 0, axis=1) if ohi.shape[1] > 3 else np.zeros(take, bool)
        done = outside | (ohi[:, 0] < 0) | ((ohi[:, 1] <= 0) & (ohi[:, 2] <= 0))
        decided += float(np.sum(np.prod(np.where(free, bhi - blo, 1.0), axis=1)[done])) / total
        rest_lo, rest_hi = blo[~done], bhi[~done]
        if len(rest_lo):
            centre = 0.5 * (rest_lo + rest_hi)
            vals = np.asarray(fn.map(len(centre))(centre[:, :n_x].T, centre[:, n_x:].T)).T
            counts = np.all(vals[:, 3:] >= 0, axis=1) & (vals[:, 0] >= 0)
            bad = counts & ((vals[:, 1] > 1e-12) | (vals[:, 2] > 0))
            for i in np.flatnonzero(bad):
                x, o = centre[i, :n_x], centre[i, n_x:]
                if _confirm(filt, x, o):
                    v = float(vals[i, 1]) if vals[i, 2] <= 0 else np.inf
                    return Certificate(
                        "refuted", (x, o), v, [], boxes, decided, time.perf_counter() - start
                    )
            widths = (rest_hi - rest_lo) / scale
            dim = np.argmax(widths, axis=1)
            rows = np.arange(len(dim))
            mid = 0.5 * (rest_lo[rows, dim] + rest_hi[rows, dim])
            left_hi, right_lo = rest_hi.copy(), rest_lo.copy()
            left_hi[rows, dim], right_lo[rows, dim] = mid, mid
            # likely violations first: boxes with the largest margin lower bound
            order = np.argsort(-olo[~done][:, 1], kind="stable")
            stack.append(
                (
                    np.concatenate([rest_lo[order], right_lo[order]]),
                    np.concatenate([left_hi[order], rest_hi[order]]),
                )
            )
            pending += 2 * len(order)
        if progress is not None:
            progress(
                {
                    "boxes": boxes,
                    "frontier": pending,
                    "decided": decided,
                    "seconds": time.perf_counter() - start,
                }
            )
    seconds = time.perf_counter() - start
    if not stack:
        return Certificate("proved", None, -np.inf, [], boxes, 1.0, seconds)
    undecided = [box for clo, chi in stack for box in zip(clo, chi, strict=True)]
    return Certificate("unknown", None, np.nan, undecided, boxes, decided, seconds)


def _confirm(filt: SSA, x: NDArray[np.float64], o: NDArray[np.float64]) -> bool:
    """A counterexample is real when the filter's own exact LP finds no safe control."""
    try:
        c, phi, active = filt.constraints(x, o[None, :])
    except ValueError:
        return False
    if not active.any():
        return False
    try:
        t_star, _ = min_violation(c)
    except ValueError:  # an empty control set: no control at all
        return True
    return t_star > 1e-12
