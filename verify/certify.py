"""Prove or refute that a safety index always admits a safe control, by interval
branch and bound.

The claim, for a box ``region`` of robot and obstacle states and optional side
conditions ``where`` (expressions that must be >= 0 for a state to count)::

    for every (x, o) in the region with phi(x, o) >= 0:
        exists u in U(x):  L_f phi + L_g phi u <= -eta phi

SSA and its variants constrain a row only where phi >= 0, so that is their claim. A CBF
constrains every row at every state (``phi_dot <= -gamma phi``, inside the safe set too),
so its filter can find no control where phi < 0 as well: ``everywhere=True`` makes the
claim over every state of the region, the CBF's with ``eta = gamma``.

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
is a counterexample, and else the box is split in two (:mod:`verify.bounds` says where).
Open boxes are split largest first, half of each batch diving toward likely violations
(:mod:`verify.frontier`), so a search that runs out of budget leaves only small boxes.
Boxes are evaluated in C when a compiler is there (:mod:`verify.interval_c`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safefilter import CBF, SSA, SafetyIndex, StateIndex
from safefilter.errors import (
    CodegenError,
    CompilerNotFoundError,
    SolverError,
    UndefinedIndexError,
)
from safefilter.index import is_real_number
from safefilter.qp import min_violation

from .bounds import NumpyStep, gradient_function, obstacle_state, splittable
from .frontier import Frontier
from .interval_c import CompiledIntervalFunction
from .resume import check as check_resume
from .resume import claim_digest, issue

log = logging.getLogger("verify.certify")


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
    claim: str = field(default="", repr=False)
    """SHA-256 of the claim (:func:`verify.resume.claim_digest`)."""
    token: str = field(default="", repr=False)
    """For an unknown result, the HMAC that lets :func:`certify` (or
    :func:`~verify.joint.certify_jointly`, for its own claims) resume it
    (:mod:`verify.resume`); empty otherwise."""


class UnsupportedControlSet(ValueError):
    """U(x) is not a box per control, so the closed-form best control does not apply."""


def require_bounded(system: object) -> None:
    """The claims are read over a bounded control box (the best control is at a corner,
    a witness is searched in it): an unbounded control is refused, with the fix."""
    lo, hi = np.asarray(system.u_min), np.asarray(system.u_max)  # type: ignore[attr-defined]
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(
            f"verify reads a bounded control box, and this system's is u_min={lo.tolist()}, "
            f"u_max={hi.tolist()}: give every control finite bounds (its actuator limits) "
            "for the claim; the filters themselves take unbounded controls."
        )


def _box_control_set(index: SafetyIndex | StateIndex) -> tuple[ca.SX, ca.SX, ca.SX]:
    """``(ulo(x), uhi(x), empty(x))``: per-control bounds from every row, and conditions
    that must be <= 0 for U(x) to be nonempty (from rows that involve no control)."""
    sys = index.system
    require_bounded(sys)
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
            lo_r, hi_r = (
                _inward_quotient(ca.SX(lower[r]), c, "lo"),
                _inward_quotient(ca.SX(upper[r]), c, "hi"),
            )
            if c < 0:
                lo_r, hi_r = (
                    _inward_quotient(ca.SX(upper[r]), c, "lo"),
                    _inward_quotient(ca.SX(lower[r]), c, "hi"),
                )
            ulo[j], uhi[j] = ca.fmax(ulo[j], lo_r), ca.fmin(uhi[j], hi_r)
    return ca.vertcat(*ulo), ca.vertcat(*uhi), ca.vertcat(*empty)


def _constant(e: ca.SX) -> float | None:
    """The value of a constant scalar expression, else None."""
    e = ca.SX(e)
    return float(ca.evalf(e)) if e.is_constant() else None


def _inward_quotient(bound: ca.SX, c: float, side: str) -> ca.SX:
    """``bound / c`` as a bound of the control set, rounded inward where CasADi would fold
    it into one double: the set certify reasons about then lies inside the true one.

    CasADi folds an operation on constants into its round-to-nearest double when the
    expression is built, and the interval program would take that double as exact; a
    rounded-up upper control bound admits controls that are not in U(x) (a false proof,
    e.g. 0.3 u <= 5200). One ulp inward covers a correctly rounded division."""
    value = _constant(bound)
    if value is None or not math.isfinite(value):
        return bound / c
    q = value / c
    return ca.SX(math.nextafter(q, -math.inf) if side == "hi" else math.nextafter(q, math.inf))


def _upper_product(a: ca.SX, b: ca.SX) -> ca.SX:
    """``a * b``, rounded up where both are constants (see :func:`_inward_quotient`)."""
    x, y = _constant(a), _constant(b)
    if x is None or y is None:
        return a * b
    p = x * y
    return ca.SX(math.nextafter(p, math.inf) if math.isfinite(p) else p)


def _upper_sum(terms: Sequence[ca.SX]) -> ca.SX:
    """The sum of ``terms``, its constant ones added in floating point and rounded up one ulp
    at every addition that was not exact (see :func:`_inward_quotient`)."""
    total, const = ca.SX(0), 0.0
    for t in terms:
        v = _constant(t)
        if v is None:
            total = total + t
            continue
        s = const + v
        exact = math.isfinite(s) and s - v == const and s - const == v
        const = s if exact or not math.isfinite(s) else math.nextafter(s, math.inf)
    return total + const if const != 0.0 else total


def margin_function(
    index: SafetyIndex | StateIndex,
    eta: float,
    where: Sequence[ca.SX] = (),
    everywhere: bool = False,
) -> ca.Function:
    """(x, o) -> [phi, margin, gap, where...]; gap > 0 means U(x) is empty. For a
    one-row state index, o is an empty column. ``everywhere``: the first output is
    1 + phi^2 instead of phi, at least 1 wherever phi is a number (and NaN where phi is),
    so every state of the region counts."""
    sys = index.system
    ulo, uhi, empty = _box_control_set(index)
    lg = index.lg.T
    # every constant here is enclosed outward: certify builds the margin from the rows, so
    # any folding of its constants is certify's own and is rounded to stay an upper bound
    best = [
        ca.fmin(_upper_product(lg[i], ulo[i]), _upper_product(lg[i], uhi[i]))
        for i in range(sys.n_u)
    ]
    margin = _upper_sum([index.lf, eta * index.phi, *best])
    gap = ca.mmax(ca.vertcat(ulo - uhi, empty))
    counts = 1 + index.phi**2 if everywhere else index.phi
    outs = [counts, margin, gap, *[ca.SX(w) for w in where]]
    return ca.Function("certify_margin", [sys.state, obstacle_state(index)], [ca.vertcat(*outs)])


def certify(
    index: SafetyIndex | StateIndex,
    x_box: tuple[ArrayLike, ArrayLike],
    o_box: tuple[ArrayLike, ArrayLike] | None,
    eta: float,
    *,
    where: Sequence[ca.SX] = (),
    everywhere: bool = False,
    max_boxes: int = 2_000_000,
    batch: int = 8192,
    progress: Callable[[dict[str, float]], None] | None = None,
    resume_from: Certificate | None = None,
    compiled: bool | None = None,
    search: str = "best",
    tighten: bool | str = True,
    max_open: int = 2_000_000,
) -> Certificate:
    """Decide the claim in the module docstring over ``x_box`` x ``o_box``.

    For a :class:`~safefilter.StateIndex` the claim is over the state box alone
    (``o_box`` None) and is made for each row on its own, as for one obstacle at a time:
    "proved" when every row is, "refuted" at the first row refuted (its counterexample),
    else "unknown"; ``max_boxes`` is the budget of each row, the counts are summed.

    Args:
        index: the safety index (its system's control set must be box-shaped).
        x_box, o_box: (lo, hi) bounds of the robot and the obstacle state (None for a
            state index).
        eta: the decay rate of the safety condition.
        where: expressions in the two states; only states where all are >= 0 count
            (e.g. a distance range).
        everywhere: make the claim at every state of the region, not only where
            phi >= 0: a CBF's (it constrains every row at every state), with eta its
            gamma. Counterexamples are then confirmed with a CBF's LP instead of SSA's.
        max_boxes: budget of evaluated boxes; then the result is ``"unknown"``.
        batch: boxes evaluated per vectorised step.
        progress: called after every step with counts (boxes, frontier, decided share).
        resume_from: the :class:`Certificate` of an unknown result of this same claim, to
            search its undecided boxes instead of the whole region; it is refused unless
            its claim and its token check (:mod:`verify.resume`), so a proof after a
            resume covers the whole region.
        compiled: evaluate boxes in C (True), in NumPy (False), or in C when a compiler
            is there (None, the default); both are sound and C is faster; their bounds
            are identical where the operations are correctly rounded and may differ by
            an ulp through the transcendental functions (:mod:`verify.interval_c`).
        search: ``"best"`` (half of each batch the largest open boxes, half a beam that
            dives toward likely violations; see :mod:`verify.frontier`) or ``"depth"``
            (depth-first only, likeliest violation first: the search as it was, whose
            ``unknown`` leaves shallow boxes).
        tighten: bound phi and the margin also with the centred (mean-value) form, where
            they are built of continuous operations, and split the side with the largest
            share of their bounds (:mod:`verify.bounds`): far fewer boxes; False for the
            natural form and the widest-side split only; ``"phi"`` for the tightening as
            it was before the margin's share and its kinks counted (CasADi's derivative of
            fmin, split where phi changes most), kept to measure against.
        max_open: open boxes above which the search turns depth-first until fewer are
            open (:class:`~verify.frontier.Frontier`); memory is about 8 bytes x the
            number of dimensions x ``max_boxes`` at worst.
    """
    if not index.per_obstacle:
        if o_box is not None and np.asarray(o_box[0]).size + np.asarray(o_box[1]).size:
            raise ValueError(
                f"state index {index.name!r} involves no obstacle; pass o_box=None (got {o_box!r})."
            )
        o_box = (np.zeros(0), np.zeros(0))
        if isinstance(index, StateIndex) and index.n_rows > 1:
            return _certify_rows(
                index, x_box, eta, where=where, everywhere=everywhere, max_boxes=max_boxes,
                batch=batch, progress=progress, resume_from=resume_from, compiled=compiled,
                search=search, tighten=tighten, max_open=max_open,
            )  # fmt: skip
    if o_box is None:
        raise ValueError("o_box is None, but a per-obstacle index needs the obstacle's bounds.")
    start = time.perf_counter()
    if tighten not in (True, False, "phi"):
        raise ValueError(f"tighten must be True, False or 'phi'; got {tighten!r}.")
    if not (is_real_number(eta) and math.isfinite(eta) and eta >= 0):
        raise ValueError(
            f"eta must be a finite number >= 0 (the decay rate in phi_dot <= -eta phi; a "
            f"CBF's gamma with everywhere=True); got {eta!r}."
        )
    if not isinstance(everywhere, bool):
        raise ValueError(f"everywhere must be True or False; got {everywhere!r}.")
    where = check_where(index, where)
    if progress is not None and not callable(progress):
        raise TypeError(
            f"progress must be a function of a dict of counts, or None; got {progress!r}."
        )
    if compiled not in (True, False, None):
        raise ValueError(f"compiled must be True, False or None; got {compiled!r}.")
    if isinstance(max_open, bool) or not isinstance(max_open, int) or max_open < 1:
        raise ValueError(f"max_open must be a positive integer; got {max_open!r}.")
    fn = margin_function(index, eta, where, everywhere)
    grad_fn = gradient_function(index, fn, kinks=tighten != "phi") if tighten else None
    ifn = interval_evaluator(fn, compiled, grad_fn)
    n_x = index.system.n_x
    lo, hi = read_region(x_box, o_box, n_x, ifn.n_in - n_x)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive integer; got {batch!r}.")
    if isinstance(max_boxes, bool) or not isinstance(max_boxes, int) or max_boxes < 0:
        raise ValueError(f"max_boxes must be an integer >= 0; got {max_boxes!r}.")
    claim = claim_digest(fn, lo, hi)
    scale = np.where(hi > lo, hi - lo, 1.0)
    free = hi > lo
    total = 1.0  # volumes are in units of the region's sides (no overflow for wide regions)
    # the confirming LP is the filter's own; SSA and CBF need eta > 0, and 1e-12 phi is far
    # below the LP's 1e-12 decision threshold for the bounded phi of a region
    filt = (CBF if everywhere else SSA)(index, max(eta, 1e-12))
    if search not in ("best", "depth"):
        raise ValueError(f"search must be 'best' or 'depth'; got {search!r}.")
    frontier = Frontier(len(lo), max_open)
    decided = 0.0
    if resume_from is None:
        frontier.push(lo[None, :], hi[None, :], np.array([np.inf]))
    else:
        slo, shi, decided = check_resume(resume_from, claim, len(lo), lo, hi)
        if search == "depth":
            frontier.push_dive(slo, shi)
        else:
            frontier.push(slo, shi, np.full(len(slo), np.inf))
    boxes = 0
    stuck: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
    while len(frontier) and boxes < max_boxes:
        blo, bhi, dived = frontier.pop(min(batch, max_boxes - boxes))
        boxes += len(blo)
        volume, rest = ifn.step(blo, bhi, scale, free, phi_only=tighten == "phi")
        decided += volume / total
        if len(rest["index"]):
            centre, vals = rest["centre"], rest["values"]
            inside = np.all(vals[:, 3:] >= 0, axis=1)
            undefined = inside & ~np.all(np.isfinite(vals[:, :2]), axis=1)
            if undefined.any():  # the filter would raise UndefinedIndexError there
                j = int(np.argmax(undefined))
                raise UndefinedIndexError(
                    f"phi or its derivatives are not finite at x={centre[j, :n_x].tolist()}, "
                    f"o={centre[j, n_x:].tolist()} ({'1 + phi^2' if everywhere else 'phi'}="
                    f"{vals[j, 0]}, margin={vals[j, 1]}), "
                    "inside the region: the filter cannot evaluate the index there, so no "
                    "claim about it holds or fails. Exclude those states (where=...) or "
                    "shrink the region."
                )
            counts = inside & (vals[:, 0] >= 0)
            bad = counts & ((vals[:, 1] > 1e-12) | (vals[:, 2] > 0))
            for i in np.flatnonzero(bad):
                x, o = centre[i, :n_x], centre[i, n_x:]
                if _confirm(filt, x, o):
                    v = float(vals[i, 1]) if vals[i, 2] <= 0 else np.inf
                    return Certificate(
                        "refuted",
                        (x, o),
                        v,
                        [],
                        boxes,
                        decided,
                        time.perf_counter() - start,
                        claim,
                    )
            # Best first: the largest open box first (measured: at a budget of 30,000 boxes
            # this decides 90% of the volume where depth-first decides 70% and ordering by
            # the margin bound 50%, and leaves no box larger than 2^-15 of the region, not
            # 2^-10). The dive is a beam: the children of its batch // 4 likeliest
            # violations (largest lower bound on the margin) stay in it, the rest join the
            # buckets. Depth-first search (or a crowded frontier) puts every child in the
            # dive, likeliest on top.
            rest_lo, rest_hi, left_hi, right_lo = (
                rest[k] for k in ("lo", "hi", "left_hi", "right_lo")
            )
            # a box no side of which can be halved in doubles stays open for good: it is
            # set aside (reported undecided) instead of being split into copies of itself
            atomic = ~splittable(rest_lo, rest_hi).any(axis=1)
            if atomic.any():
                stuck += list(zip(rest_lo[atomic], rest_hi[atomic], strict=True))
                keep = ~atomic
                rest = {k: v[keep] for k, v in rest.items()}
                rest_lo, rest_hi, left_hi, right_lo = (
                    rest[k] for k in ("lo", "hi", "left_hi", "right_lo")
                )
            deep = search == "depth" or frontier.crowded
            dive = np.flatnonzero(dived[rest["index"]] | deep)
            dive = dive[np.argsort(-rest["margin_lo"][dive], kind="stable")]
            if not deep:
                dive = dive[: max(1, batch // 4)]
            size = np.prod(np.where(free, (rest_hi - rest_lo) / scale, 1.0), axis=1)
            frontier.push_halves(rest_lo, rest_hi, left_hi, right_lo, dive, size)
        report(progress, boxes, len(frontier), decided, start)
    seconds = time.perf_counter() - start
    if not len(frontier) and not stuck:
        return Certificate("proved", None, -np.inf, [], boxes, 1.0, seconds, claim)
    left = frontier.boxes() + stuck
    return Certificate(
        "unknown", None, np.nan, left, boxes, decided, seconds, claim, issue(claim, left, decided)
    )


def _certify_rows(
    index: StateIndex, x_box: tuple[ArrayLike, ArrayLike], eta: float, **kw: Any
) -> Certificate:
    """:func:`certify` of every row of a state index, one at a time (see its docstring)."""
    if kw.get("resume_from") is not None:
        raise ValueError(
            "resume_from names boxes of one claim; certify the rows one at a time "
            "(index.row(i)) to resume a state index of several rows."
        )
    done: list[Certificate] = []
    for i in range(index.n_rows):
        done.append(certify(index.row(i), x_box, None, eta, **kw))
        if done[-1].status == "refuted":
            break
    last = done[-1]
    proved = all(c.status == "proved" for c in done)
    status = "refuted" if last.status == "refuted" else ("proved" if proved else "unknown")
    violation = last.violation if status == "refuted" else (-np.inf if proved else np.nan)
    return Certificate(
        status,
        last.counterexample if status == "refuted" else None,
        violation,
        [b for c in done for b in c.undecided],
        sum(c.boxes for c in done),
        float(np.mean([c.proved_fraction for c in done])),
        sum(c.seconds for c in done),
    )


def report(
    progress: Callable[[dict[str, float]], None] | None,
    boxes: int,
    open_boxes: int,
    decided: float,
    start: float,
) -> None:
    """Call ``progress`` (if any) with the counts of a search after a step."""
    if progress is not None:
        seconds = time.perf_counter() - start
        progress({"boxes": boxes, "frontier": open_boxes, "decided": decided, "seconds": seconds})


def read_region(
    x_box: tuple[ArrayLike, ArrayLike],
    o_box: tuple[ArrayLike, ArrayLike],
    n_x: int,
    n_o: int,
    obstacles: int = 1,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The region's (lo, hi) over (x, o), checked: the right sizes, lo <= hi, finite (interval
    bounds over an infinite box prove nothing about its interior, and sampling needs one).
    With ``obstacles`` = K the o part is K obstacles' states stacked, each in ``o_box``."""
    try:
        lo = np.concatenate([np.atleast_1d(np.asarray(b[0], float)) for b in (x_box, o_box)])
        hi = np.concatenate([np.atleast_1d(np.asarray(b[1], float)) for b in (x_box, o_box)])
    except (TypeError, ValueError, IndexError) as exc:
        raise ValueError(
            f"x_box and o_box must each be (lo, hi) of {n_x} and {n_o} numbers; got "
            f"x_box={x_box!r}, o_box={o_box!r} ({exc})."
        ) from None
    if lo.shape != (n_x + n_o,) or hi.shape != lo.shape or np.any(lo > hi):
        raise ValueError(
            f"x_box and o_box must bound {n_x} and {n_o} states with lo <= hi; "
            f"got lo={lo.tolist()}, hi={hi.tolist()}."
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(
            f"the region's bounds must be finite numbers; got lo={lo.tolist()}, "
            f"hi={hi.tolist()}. Interval bounds over an infinite box prove nothing about its "
            "interior; bound the region (the states the claim is about)."
        )
    return (
        np.concatenate([lo[:n_x], np.tile(lo[n_x:], obstacles)]),
        np.concatenate([hi[:n_x], np.tile(hi[n_x:], obstacles)]),
    )


def check_where(index: SafetyIndex | StateIndex, where: object) -> list[ca.SX]:
    """The side conditions as a list of scalar expressions (a list of them, or one CasADi
    column, whose entries each count), each in the index's states only."""
    if isinstance(where, ca.SX):
        where = [where[i] for i in range(where.numel())]
    elif isinstance(where, (str, bytes)) or not isinstance(where, Sequence):
        raise TypeError(
            f"where must be a list of CasADi expressions (or one column of them), each >= 0 "
            f"at the states that count; got {type(where).__name__}."
        )
    states = ca.vertcat(index.system.state, obstacle_state(index))
    allowed = {s.name() for s in ca.symvar(states)}
    conditions = []
    for i, w in enumerate(where):
        try:
            w = ca.SX(w)
        except (NotImplementedError, TypeError, RuntimeError):
            raise TypeError(f"where[{i}] is not a CasADi expression; got {w!r}.") from None
        if w.numel() != 1:
            raise ValueError(f"where[{i}] must be one expression; got a {w.shape} matrix ({w}).")
        conditions.append(w)
        extra = sorted({s.name() for s in ca.symvar(w)} - allowed)
        if extra:
            what = "robot and obstacle states" if index.per_obstacle else "robot state"
            raise ValueError(
                f"where[{i}] ({w}) uses symbols {extra} that are not the {what} of index "
                f"{index.name!r}; write it in those (a state index has no obstacle state), "
                "or give certify_filter where as a function of each index."
            )
    return conditions


def interval_evaluator(
    fn: ca.Function, compiled: bool | None = None, grad_fn: ca.Function | None = None
) -> NumpyStep | CompiledIntervalFunction:
    """The branch-and-bound step over ``fn`` (and the centred form with ``grad_fn``): in C
    when ``compiled`` is True, in NumPy when False; None compiles when a C compiler is
    there and falls back to NumPy (logged) when not. Both are sound (see
    :mod:`verify.interval_c` for where their bounds may differ)."""
    if compiled is False:
        return NumpyStep(fn, grad_fn)
    try:
        return CompiledIntervalFunction(fn, grad_fn)
    except (CodegenError, CompilerNotFoundError) as exc:
        if compiled:
            raise
        log.log(
            logging.INFO if isinstance(exc, CompilerNotFoundError) else logging.WARNING,
            "certify evaluates boxes in NumPy (%s)",
            exc,
        )
        return NumpyStep(fn, grad_fn)


def _confirm(filt: SSA | CBF, x: NDArray[np.float64], o: NDArray[np.float64]) -> bool:
    """A counterexample is real when the filter's own exact LP finds no safe control."""
    try:
        c, phi, active = filt.constraints(x, o[None, :])
    except ValueError:
        return False
    if not active.any():
        return False
    try:
        t_star, _ = min_violation(c)
    except SolverError:  # the LP gave no answer (extreme numbers): not confirmed, go on
        return False
    except ValueError:  # an empty control set: no control at all
        return True
    return t_star > 1e-12
