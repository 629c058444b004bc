"""Certify a filter's rows together: wherever it constrains some, one control meets all.

:func:`~verify.claims.certify_filter` decides each index on its own. A filter with several
constraints can still find no control where two rows that each have one ask for opposite
ones (a headway that must brake and a minimum speed that must accelerate).
:func:`certify_jointly` decides, over a box of robot and obstacle states (and side
conditions ``where`` >= 0)::

    wherever the filter constrains a row at (x, o):
        exists u in U(x):  L_f phi_i + L_g phi_i u <= -c_i phi_i  for every row i it constrains

with the rows of its state indices and of each per-obstacle index for each of the
``obstacles`` obstacles o (one by default; their states stacked, each in the same box),
c_i each index's decay rate, and "constrains" read from the filter: phi_i >= 0 for SSA and
its variants, every row for a CBF.

No closed form gives the best control for several rows, so every box carries a witness,
one control u*, tried in turn: its parent's; the best corner, at the box's centre, of
the controls in U(x) at every state of the box (U(x) read as a box per control as
:func:`~verify.certify.certify` reads it, its bounds enclosed over the box); and, where a
corner may not be best (several rows may be constrained, or U(x) is not such a box), the
phase-one LP's (:func:`safefilter.qp.min_violation`: the control that maximises the
smallest normalised slack) at the centre over the rows that may be constrained in the
box. The box is proved when interval arithmetic (:mod:`verify.interval`, natural and
centred form) shows, for every state in it, that u* lies in U(x) (the control box and
every input constraint, of any shape) and meets every row that may be constrained there.
A box that is not is split in two, on the side with the largest share of the bounds of
the rows left open (the widest side relative to the region where that is unknown). Where
the filter's own LP over the rows it constrains at a centre finds no control (slack above
1e-12, as :func:`~verify.certify.certify` confirms), that centre is the counterexample.
For one row a corner is the best control, so the claim costs about what certify's does.

The witness makes the claim's "exists" a "for all" over a box, which natural interval
bounds decide once boxes are small against the slack, so a claim that holds with no slack
somewhere (the rows' controls meet in one point) is left ``unknown`` near there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import time
from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safefilter import ProbabilisticShield, SafetyFilter, SafetyIndex, StateIndex
from safefilter.errors import (
    CodegenError,
    CompilerNotFoundError,
    EmptyControlSetError,
    SolverError,
    UndefinedIndexError,
)
from safefilter.qp import min_violation

from .bounds import _kink_form, centred_form_applies, splittable
from .certify import (
    Certificate,
    UnsupportedControlSet,
    _box_control_set,
    check_where,
    read_region,
    report,
    require_bounded,
)
from .frontier import Frontier
from .interval import IntervalFunction
from .interval_c import CompiledIntervalFunction
from .interval_ops import _down, _mul, _up
from .resume import check as check_resume
from .resume import claim_digest, issue

log = logging.getLogger("verify.joint")
Array = NDArray[np.float64]
Evaluator = IntervalFunction | CompiledIntervalFunction


def joint_function(
    filt: SafetyFilter, where: Sequence[ca.SX] = (), obstacles: int = 1
) -> ca.Function:
    """(x, o, u) -> [phi_1..k, r_1..k, hard..., where..., ulo, uhi] over the filter's rows with
    ``obstacles`` obstacles, whose states o stacks (in the order of :attr:`~safefilter.
    SafetyFilter.rows`): ``r_i = L_f phi_i + L_g phi_i u + c_i phi_i`` (a row is met where
    r_i <= 0) and ``hard`` the input constraints as ``A(x) u - upper(x)`` and ``lower(x) -
    A(x) u`` (u is in U(x) where all are <= 0 and u is in the control box). A side
    condition in the obstacle's state holds for each obstacle. ``ulo, uhi``: U(x) as a
    box per control where it is one (:func:`~verify.certify.certify` reads it so), else
    the control box: the corners a witness is first looked for among."""
    sys = filt.system
    x, u = sys.state, ca.SX.sym("u", sys.n_u)
    n_o = filt.n_obstacle
    count = obstacles if filt.obstacle_indices else 0
    o = ca.SX.sym("o", n_o * count)
    each = [o[j * n_o : (j + 1) * n_o] for j in range(count)]
    decay = {id(i): c for i, c in zip(filt.indices, filt.decays, strict=True)}
    phis, rows = [], []

    def add(phi: ca.SX, lf: ca.SX, lg: ca.SX, c: float) -> None:
        for r in range(phi.numel()):
            phis.append(phi[r])
            rows.append(lf[r] + ca.mtimes(lg[r, :], u) + c * phi[r])

    for index in filt.obstacle_indices:  # index by index, each obstacle in turn
        for o_j in each:
            parts = (index.phi, index.lf, index.lg)
            phi, lf, lg = (ca.substitute(e, index.obstacle.state, o_j) for e in parts)
            add(phi, lf, lg, decay[id(index)])
    for sidx in filt.state_indices:
        add(sidx.phi, sidx.lf, sidx.lg, decay[id(sidx)])
    hard = []
    if sys.n_input_constraints:
        lower, a, upper = sys.input_constraint_fn(x)
        au = ca.mtimes(a, u)
        hard = [au - upper, lower - au]
    conditions = []
    first = filt.obstacle_indices[0].obstacle.state if filt.obstacle_indices else None
    for w in where:
        w = ca.SX(w)
        if first is None or not ca.depends_on(w, first):
            conditions.append(w)
        else:
            conditions += [ca.substitute(w, first, o_j) for o_j in each]
    require_bounded(sys)
    try:  # U(x) as a box per control, as certify reads it, where it is one
        ulo, uhi, _ = _box_control_set(filt.indices[0])
    except UnsupportedControlSet:  # coupled controls: the control box (the LP does the rest)
        ulo, uhi = ca.SX(ca.DM(sys.u_min)), ca.SX(ca.DM(sys.u_max))
    outs = ca.vertcat(*phis, *rows, *hard, *conditions, ulo, uhi)
    return ca.Function("certify_jointly", [x, o, u], [outs])


def joint_gradient(fn: ca.Function, k: int) -> ca.Function | None:
    """(x, o, u) -> d[phi_1..k, r_1..k] / d(x, o), output by output, for the centred form
    (:mod:`verify.bounds`); None where it does not apply (a jump in phi or a row)."""
    x, o, u = (ca.SX.sym(fn.name_in(i), fn.size1_in(i)) for i in range(3))
    first = ca.Function("rows", [x, o, u], [ca.SX(fn(x, o, u))[: 2 * k]])
    if not centred_form_applies(first):
        return None
    grads = ca.jacobian(_kink_form(first, [x, o, u]), ca.vertcat(x, o))
    return ca.Function("certify_jointly_gradients", [x, o, u], [ca.densify(ca.vec(grads.T))])


def _evaluator(fn: ca.Function, compiled: bool | None) -> Evaluator:
    """Interval bounds of ``fn`` in C (True), NumPy (False) or C where a compiler is."""
    if compiled is False:
        return IntervalFunction(fn)
    try:
        return CompiledIntervalFunction(fn)
    except (CodegenError, CompilerNotFoundError) as exc:
        if compiled:
            raise
        log.log(
            logging.INFO if isinstance(exc, CompilerNotFoundError) else logging.WARNING,
            "certify_jointly evaluates boxes in NumPy (%s)",
            exc,
        )
        return IntervalFunction(fn)


class _Claim:
    """The claim over boxes of (x, o) for one filter: bounds, witnesses, confirmations."""

    def __init__(
        self, filt: SafetyFilter, where: list[ca.SX], obstacles: int, compiled: bool | None
    ) -> None:
        self.filt = filt
        self.count = obstacles if filt.obstacle_indices else 0
        self.fn = joint_function(filt, where, obstacles)
        self.ifn = _evaluator(self.fn, compiled)
        self.k = filt.rows.size(self.count)
        k = self.k
        self.n_x, self.n_u = filt.system.n_x, filt.system.n_u
        m = self.n_u
        hard_end = 2 * k + 2 * filt.system.n_input_constraints
        self.hard = slice(2 * k, hard_end)
        self.where = slice(hard_end, self.ifn.n_out - 2 * m)
        self.n_where = self.where.stop - self.where.start
        self.ulo, self.uhi = slice(self.where.stop, -m), slice(self.ifn.n_out - m, None)
        grad = joint_gradient(self.fn, self.k)
        self.gfn = None if grad is None else _evaluator(grad, compiled)
        self.lp_only = False
        try:  # U(x) a box per control: the corners hold the best control of one row
            _box_control_set(filt.indices[0])
            self.box_form = True
        except UnsupportedControlSet:
            self.box_form = False
        self.u_min, self.u_max = filt.system.u_min, filt.system.u_max

    def obstacles(self, o: Array) -> Array | None:
        """The obstacle rows the filter takes, from their stacked states."""
        return o.reshape(self.count, -1) if self.filt.obstacle_indices else None

    def decided(
        self, lo: Array, hi: Array, u: Array
    ) -> tuple[NDArray[np.bool_], Array, Array | None, Array]:
        """Which boxes are proved with witness ``u`` (one per box), each box's upper bounds
        of phi (which rows may be constrained), where the centred form applies each side's
        share of the bounds of the rows left open (where to split), and the box of
        controls in U(x) at every state of the box (lo, hi stacked; lo > hi if none)."""
        zlo, zhi = np.hstack([lo, u]), np.hstack([hi, u])
        olo, ohi = self.ifn(zlo, zhi)
        controls = np.hstack([ohi[:, self.ulo], olo[:, self.uhi]])
        has_u = np.all(np.isfinite(u), axis=1)
        done, phi_hi = self._judge(ohi, has_u)
        if self.gfn is None or done.all():
            return done, phi_hi, None, controls
        n, k = lo.shape[1], self.k
        b = np.flatnonzero(~done)
        glo, ghi = self.gfn(zlo[b], zhi[b])
        c = 0.5 * (zlo[b] + zhi[b])
        clo, chi = self.ifn(c, c)
        d_lo, d_hi = _down(lo[b] - c[:, :n]), _up(hi[b] - c[:, :n])
        spread = []
        for j in range(2 * k):
            s_lo, s_hi = clo[:, j], chi[:, j]
            g_lo, g_hi = glo[:, j * n : (j + 1) * n], ghi[:, j * n : (j + 1) * n]
            for i in range(n):
                p_lo, p_hi = _mul(g_lo[:, i], g_hi[:, i], d_lo[:, i], d_hi[:, i])
                s_lo, s_hi = _down(s_lo + p_lo), _up(s_hi + p_hi)
            with np.errstate(invalid="ignore", over="ignore"):  # NaN keeps the natural one
                ohi[b, j] = np.where(s_hi < ohi[b, j], s_hi, ohi[b, j])
                olo[b, j] = np.where(s_lo > olo[b, j], s_lo, olo[b, j])
                spread.append(np.maximum(np.abs(g_lo), np.abs(g_hi)) * (hi[b] - lo[b]))
        done[b], phi_hi[b] = self._judge(ohi[b], has_u[b])
        # split where the rows left open change most: a row is open where it may be
        # constrained and unmet; under SSA, phi's own change counts while it straddles 0
        share = np.zeros((len(b), n))
        with np.errstate(invalid="ignore", over="ignore"):
            for j in range(k):
                row_open = (ohi[b, k + j] > 0) & ~(ohi[b, j] < 0)
                share += np.where(row_open[:, None], spread[k + j], 0.0)
                if not self.filt.constrain_all:
                    straddles = row_open & ~(olo[b, j] >= 0)
                    share += np.where(straddles[:, None], spread[j], 0.0)
        smear = np.full(lo.shape, np.nan)
        smear[b] = share
        return done, phi_hi, smear, controls

    def _judge(self, ohi: Array, has_u: NDArray[np.bool_]) -> tuple[NDArray[np.bool_], Array]:
        """From the upper bounds over each box: proved, and phi's upper bounds."""
        k = self.k
        phi_hi, r_hi = ohi[:, :k], ohi[:, k : 2 * k]
        hard_hi, where_hi = ohi[:, self.hard], ohi[:, self.where]
        outside = np.any(where_hi < 0, axis=1)
        if self.filt.constrain_all:
            free = np.zeros(len(ohi), bool)
            met = np.all(r_hi <= 0, axis=1)
        else:
            free = np.all(phi_hi < 0, axis=1)  # no row constrained anywhere in the box
            met = np.all((phi_hi < 0) | (r_hi <= 0), axis=1)
        met &= np.all(hard_hi <= 0, axis=1) & has_u
        return outside | free | met, phi_hi.copy()

    def worst(self, centre: Array, u: Array) -> Array:
        """Each witness's largest row at its box's centre over the rows the filter
        constrains there (-inf where none is, or there is no witness)."""
        if not len(centre):
            return np.zeros(0)
        out = self.ifn.point(np.hstack([centre, u]))
        k = self.k
        phi, r = out[:, :k], out[:, k : 2 * k]
        on = np.ones(phi.shape, bool) if self.filt.constrain_all else phi >= 0
        with np.errstate(invalid="ignore"):
            score = np.max(np.where(on, r, -np.inf), axis=1)
        return np.where(np.isnan(score), -np.inf, score)

    def maybe(self, phi_hi: Array) -> NDArray[np.bool_]:
        """Which rows may be constrained somewhere in each box."""
        return np.ones(phi_hi.shape, bool) if self.filt.constrain_all else ~(phi_hi < 0)

    def inside(self, centre: Array) -> NDArray[np.bool_]:
        """Whether each centre meets the side conditions."""
        if not self.n_where:
            return np.ones(len(centre), bool)
        pts = np.hstack([centre, np.zeros((len(centre), self.n_u))])  # where has no u
        return np.all(self.ifn.point(pts)[:, self.where] >= 0, axis=1)

    def corners(
        self, centre: Array, phi_hi: Array, controls: Array
    ) -> tuple[Array, NDArray[np.bool_]]:
        """The best corner of each box's ``controls`` (see :meth:`decided`: in U(x) at
        every state of the box where U(x) is a box per control) at its centre, the one
        whose largest row over the rows that may be constrained in the box is least, all
        boxes at once; and whether it meets those rows and U(x) there (NaN where the box
        of controls is empty or not finite, or has more than 2^6 corners)."""
        m, b = self.n_u, len(centre)
        if m > 6 or not b:
            return np.full((b, m), np.nan), np.zeros(b, bool)
        low, high = _inward(controls, m)
        bits = (np.arange(2**m)[:, None] >> np.arange(m)[None, :]) & 1  # (q, m)
        q = len(bits)
        corner = np.where(bits[None] == 1, high[:, None, :], low[:, None, :])  # (b, q, m)
        out = self.ifn.point(np.hstack([np.repeat(centre, q, 0), corner.reshape(b * q, m)]))
        k = self.k
        r = out[:, k : 2 * k].reshape(b, q, k)
        hard = out[:, self.hard].reshape(b, q, -1) if self.hard.stop > self.hard.start else None
        maybe = self.maybe(phi_hi)
        with np.errstate(invalid="ignore"):
            score = np.max(np.where(maybe[:, None, :], r, -np.inf), axis=2)
            if hard is not None:
                score = np.where(np.all(hard <= 0, axis=2), score, np.inf)
        usable = np.all(np.isfinite(controls), axis=1) & np.all(low <= high, axis=1)
        score = np.where(np.isnan(score) | ~usable[:, None], np.inf, score)
        best = np.argmin(score, axis=1)
        pick = corner[np.arange(b), best]
        return np.where(usable[:, None], pick, np.nan), score[np.arange(b), best] <= 0

    def witness(self, centre: Array, phi_hi: Array, controls: Array) -> tuple[Array, bool]:
        """The LP's control at the centre over the rows that may be constrained in the box
        (NaN where there is none, or U is empty there), and whether it meets them all
        there (then the rows the filter constrains at the centre have a control too).
        The LP's controls are those of ``controls`` (in U(x) all over the box) where that
        holds any, else U at the centre."""
        x, o = centre[: self.n_x], centre[self.n_x :]
        rows = self.maybe(phi_hi[None])[0]
        if not rows.any():
            return np.full(self.n_u, np.nan), False
        try:
            c, _, _ = self.filt.constraints(x, self.obstacles(o), rows)
        except UndefinedIndexError:  # no witness where phi is undefined
            return np.full(self.n_u, np.nan), False
        # the LP's answer is a vertex, on the input constraints as often as not, and one
        # rounding past them fails the interval check: solve with them pulled in a little
        inward = dataclasses.replace(c, input_b=c.input_b - 1e-9 * (1.0 + np.abs(c.input_b)))
        low, high = _inward(controls[None], self.n_u)
        tries = [inward, c]
        if np.all(np.isfinite(controls)) and np.all(low <= high):
            tries.insert(0, dataclasses.replace(inward, u_min=low[0], u_max=high[0]))
        for lp in tries:
            try:
                t_star, u = min_violation(lp)
            except ValueError:  # U(x) empty here (or the LP not certified)
                continue
            return np.clip(u, self.u_min, self.u_max), bool(t_star <= 0)
        return np.full(self.n_u, np.nan), False

    def refutes(self, centre: Array) -> float | None:
        """The filter's own slack at the centre where it finds no control, else None."""
        x, o = centre[: self.n_x], centre[self.n_x :]
        c, _, active = self.filt.constraints(x, self.obstacles(o))
        if not active.any():
            return None
        try:
            t_star, _ = min_violation(c)
        except EmptyControlSetError:
            return math.inf
        except SolverError:  # the LP gave no answer (extreme numbers): not confirmed
            return None
        return t_star if t_star > 1e-12 else None


def certify_jointly(
    filt: SafetyFilter,
    x_box: tuple[ArrayLike, ArrayLike],
    o_box: tuple[ArrayLike, ArrayLike] | None = None,
    *,
    where: Sequence[ca.SX] = (),
    obstacles: int = 1,
    max_boxes: int = 200_000,
    batch: int = 512,
    compiled: bool | None = None,
    progress: Callable[[dict[str, float]], None] | None = None,
    max_open: int = 2_000_000,
    witnesses: str = "auto",
    resume_from: Certificate | None = None,
) -> Certificate:
    """Decide the claim in the module docstring over ``x_box`` x ``o_box``.

    Args:
        filt: an :class:`~safefilter.SSA`, :class:`~safefilter.AdaptedSSA`,
            :class:`~safefilter.CBF` or :class:`~safefilter.LinearCBF`.
        x_box: (lo, hi) of the robot state.
        o_box: (lo, hi) of each obstacle's state (None when the filter has no
            per-obstacle index).
        where: expressions in the robot state (and the first per-obstacle index's obstacle
            state, then for each obstacle); only states where all are >= 0 count.
        obstacles: how many obstacles at once, each anywhere in ``o_box`` (the claim is
            over ``x_box`` x ``o_box`` ^ obstacles: one more obstacle adds its state's
            dimensions to the search).
        max_boxes: budget of evaluated boxes; then the result is ``"unknown"``.
        batch: boxes bounded per vectorised step (each undecided one solves one or two
            small LPs).
        compiled: as for :func:`~verify.certify.certify`.
        progress: as for :func:`~verify.certify.certify`.
        max_open: as for :func:`~verify.certify.certify`.
        witnesses: ``"auto"`` (the parent's, then the best corner, then the LP's where a
            corner may not be best) or ``"lp"`` (the LP's at every box the parent's does
            not decide: the simple way, kept to measure against).
        resume_from: the :class:`~verify.certify.Certificate` of an unknown result of this
            same joint claim, to search its undecided boxes instead of the whole region;
            refused unless its claim and token check (:mod:`verify.resume`), so a proof
            after a resume covers the whole region.

    Returns a :class:`~verify.certify.Certificate` whose ``violation`` is, at a
    counterexample, the filter's slack there (``inf`` where U(x) is empty).
    """
    start = time.perf_counter()
    if isinstance(filt, ProbabilisticShield):
        raise ValueError(
            "a ProbabilisticShield has no Lie-derivative rows to certify: it scores candidate "
            "velocities instead; certify the index it scores with certify(index, ...)."
        )
    if not isinstance(filt, SafetyFilter):
        raise TypeError(f"certify_jointly needs a safety filter; got {type(filt).__name__}.")
    if filt.obstacle_indices and o_box is None:
        raise ValueError(
            f"{type(filt).__name__} has per-obstacle indices "
            f"({[i.name for i in filt.obstacle_indices]}): pass o_box, the obstacle's bounds."
        )
    if not filt.obstacle_indices and o_box is not None:
        raise ValueError(
            f"{type(filt).__name__} has no per-obstacle index; pass o_box=None (got {o_box!r})."
        )
    first: SafetyIndex | StateIndex = (filt.obstacle_indices or filt.indices)[0]
    conditions = check_where(first, where)
    for name, value, least in (
        ("max_boxes", max_boxes, 0),
        ("batch", batch, 1),
        ("max_open", max_open, 1),
        ("obstacles", obstacles, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an integer >= {least}; got {value!r}.")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be a function of a dict of counts; got {progress!r}.")
    if compiled not in (True, False, None):
        raise ValueError(f"compiled must be True, False or None; got {compiled!r}.")
    if witnesses not in ("auto", "lp"):
        raise ValueError(f"witnesses must be 'auto' or 'lp'; got {witnesses!r}.")
    claim = _Claim(filt, conditions, obstacles, compiled)
    claim.lp_only = witnesses == "lp"
    empty = (np.zeros(0), np.zeros(0))
    lo, hi = read_region(  # each obstacle anywhere in o_box
        x_box, empty if o_box is None else o_box, claim.n_x, filt.n_obstacle, claim.count
    )
    # the program holds the rows, decays, control set, side conditions and obstacles; which
    # rows count where (SSA's or a CBF's) is the filter's, so it joins the digest
    mode = "joint, every row" if filt.constrain_all else "joint, rows with phi >= 0"
    digest = hashlib.sha256((claim_digest(claim.fn, lo, hi) + mode).encode()).hexdigest()
    seeds = (lo[None], hi[None], 0.0)  # the whole region, or what a resumed search left
    if resume_from is not None:
        seeds = check_resume(resume_from, digest, len(lo), lo, hi)
    return _search(claim, lo, hi, seeds, max_boxes, batch, progress, max_open, start, digest)


def _inward(controls: Array, m: int) -> tuple[Array, Array]:
    """The boxes of controls (lo, hi stacked per row) pulled in by 1e-9 of their width on
    each side: a witness on a bound that varies over a box fails the interval check by a
    rounding."""
    low, high = controls[:, :m], controls[:, m:]
    with np.errstate(invalid="ignore", over="ignore"):
        pull = np.where(high > low, 1e-9 * (high - low), 0.0)
    return low + pull, high - pull


def _witnesses(
    claim: _Claim, blo: Array, bhi: Array, u: Array
) -> tuple[NDArray[np.bool_], Array, NDArray[np.bool_], Array, Array, NDArray[np.bool_]]:
    """Try each box's witnesses in turn: its parent's, the best corner of the control box,
    the LP's (also where the centre is outside ``where``: a box across its edge needs one
    too). Returns which boxes are proved, the witness each keeps, whether it meets the
    rows at the centre, the split shares, the centres and which meet ``where``."""
    m = claim.n_u
    done, phi_hi, _, controls = claim.decided(blo, bhi, u)
    smear = np.full(blo.shape, np.nan)
    centre = 0.5 * (blo + bhi)
    inside = np.zeros(len(blo), bool)
    inside[~done] = claim.inside(centre[~done])
    met = np.zeros(len(blo), bool)

    def attempt(which: NDArray[np.intp], cand: Array, ok: NDArray[np.bool_]) -> None:
        if len(which):
            done[which], _, sm, _ = claim.decided(blo[which], bhi[which], cand)
            u[which], met[which] = cand, met[which] | ok
            if sm is not None:
                smear[which] = sm

    todo = np.flatnonzero(~done & (not claim.lp_only))
    attempt(todo, *claim.corners(centre[todo], phi_hi[todo], controls[todo]))
    # the LP, where a corner may not be the best: several rows, or U(x) not a box
    several = np.sum(claim.maybe(phi_hi), axis=1) > 1
    todo = np.flatnonzero(~done & (several | (not claim.box_form) | claim.lp_only))
    lp = [claim.witness(centre[i], phi_hi[i], controls[i]) for i in todo]
    cand = np.array([w for w, _ in lp]).reshape(-1, m)
    attempt(todo, cand, np.array([t for _, t in lp], bool))
    return done, u, met, smear, centre, inside


def _search(
    claim: _Claim,
    lo: Array,
    hi: Array,
    seeds: tuple[Array, Array, float],
    max_boxes: int,
    batch: int,
    progress: Callable[[dict[str, float]], None] | None,
    max_open: int,
    start: float,
    digest: str,
) -> Certificate:
    """The branch and bound from ``seeds`` (lo rows, hi rows, the fraction decided);
    boxes are (x, o) then the witness u (never split)."""
    n, m = len(lo), claim.n_u
    scale = np.where(hi > lo, hi - lo, 1.0)
    free = hi > lo
    total = 1.0  # volumes are in units of the region's sides (no overflow for wide regions)
    frontier = Frontier(n + m, max_open)
    slo, shi, decided = seeds
    u0 = np.full((len(slo), m), np.nan)  # no witness yet: each box finds its own
    frontier.push(np.hstack([slo, u0]), np.hstack([shi, u0]), np.full(len(slo), np.inf))
    boxes = 0
    stuck: list[tuple[Array, Array]] = []
    while len(frontier) and boxes < max_boxes:
        blo, bhi, dived = frontier.pop(min(batch, max_boxes - boxes))
        boxes += len(blo)
        blo, bhi, u = blo[:, :n], bhi[:, :n], blo[:, n:]
        done, u, met, smear, centre, inside = _witnesses(claim, blo, bhi, u)
        volume = np.prod(np.where(free, (bhi - blo) / scale, 1.0), axis=1)
        decided += float(np.sum(volume[done])) / total
        for i in np.flatnonzero(~done & inside & ~met):
            slack = claim.refutes(centre[i])
            if slack is not None:
                x, o = centre[i, : claim.n_x], centre[i, claim.n_x :]
                seconds = time.perf_counter() - start
                return Certificate("refuted", (x, o), slack, [], boxes, decided, seconds, digest)
        rest = np.flatnonzero(~done)
        r_lo, r_hi, witness, sm = blo[rest], bhi[rest], u[rest], smear[rest]
        can = splittable(r_lo, r_hi)
        atomic = ~can.any(axis=1)
        stuck += list(zip(r_lo[atomic], r_hi[atomic], strict=True))
        keep = rest[~atomic]
        r_lo, r_hi, can = r_lo[~atomic], r_hi[~atomic], can[~atomic]
        witness, sm = witness[~atomic], np.where(can, sm[~atomic], 0.0)
        rows = np.arange(len(r_lo))
        dim = np.argmax(np.where(can, (r_hi - r_lo) / scale, -1.0), axis=1)
        ok = np.all(np.isfinite(sm), axis=1) & (sm.max(axis=1, initial=0.0) > 0)
        dim = np.where(ok, np.argmax(np.where(ok[:, None], sm, 0.0), axis=1), dim)
        mid = 0.5 * (r_lo[rows, dim] + r_hi[rows, dim])
        left_hi, right_lo = r_hi.copy(), r_lo.copy()
        left_hi[rows, dim], right_lo[rows, dim] = mid, mid
        # as certify's search (verify.frontier): half of each batch is a dive, whose
        # batch // 4 likeliest violations (the witness's worst row at the centre) keep
        # their children in it; the rest go to the buckets, largest first
        deep = frontier.crowded
        dive = np.flatnonzero(dived[keep] | deep)
        dive = dive[np.argsort(-claim.worst(centre[keep[dive]], witness[dive]), kind="stable")]
        if not deep:
            dive = dive[: max(1, batch // 4)]
        size = np.prod(np.where(free, (r_hi - r_lo) / scale, 1.0), axis=1)
        lo_w, hi_w, left_w, right_w = (  # the children carry the witness as fixed sides
            np.hstack([b, witness]) for b in (r_lo, r_hi, left_hi, right_lo)
        )
        frontier.push_halves(lo_w, hi_w, left_w, right_w, dive, size)
        report(progress, boxes, len(frontier), decided, start)
    seconds = time.perf_counter() - start
    if not len(frontier) and not stuck:
        return Certificate("proved", None, -np.inf, [], boxes, 1.0, seconds, digest)
    left = [(b[0][:n], b[1][:n]) for b in frontier.boxes()] + stuck
    return Certificate(
        "unknown", None, np.nan, left, boxes, decided, seconds, digest,
        issue(digest, left, decided),
    )  # fmt: skip


__all__ = ["certify_jointly", "joint_function"]
