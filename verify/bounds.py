"""What ``certify`` evaluates on a box, and one step of its branch and bound in NumPy.

The margin function (:func:`verify.certify.margin_function`) gives, per state, phi, the
margin, the emptiness gap of U(x) and the side conditions. Over a box, its natural
interval enclosure decides most boxes; the rest are tightened with the centred
(mean-value) form, which needs the gradients of phi and of the margin
(:func:`gradient_function`)::

    f(z) in f(c) + sum_i grad_i f(box) (z_i - c_i)        for z in the box, c its centre

The natural form's overestimate shrinks linearly with the box, the centred form's
quadratically, so near where the claim is tight (the margin close to zero) the centred
form decides boxes several levels earlier. The margin has kinks (the best control is a
min over each control's bounds); its gradient is taken of the same function with every
fmin and fmax written through fabs (:func:`_kink_form`), whose enclosure contains the
generalised gradient at a kink.

An undecided box is open because it may straddle phi = 0 and its margin may be above 0.
It is split on the side with the largest share of those bounds: ``|d f / d z_i| *
width_i / width(f)`` summed over f = phi (while the box may straddle phi = 0) and f =
the margin. Splitting by phi alone (the rule before) split a box that lies on phi = 0
but is open only through its margin on sides phi does not depend on, down to widths of
1e-300. A side too narrow to halve in doubles is never chosen, and a box with no side
left to halve is set aside as undecided. Without gradients the widest side (relative to
the region) is split.

:class:`NumpyStep` is the reference; ``csrc/interval_driver.c`` does the same operation
for operation. What is identical: every correctly rounded operation (+ - * / sqrt, the
comparisons, fmin, fmax, fabs) and every widening, so functions built of those give the
same bounds, bit for bit (the tests check it on every operation and on special values).
What is not: exp, log, sin, cos and pow come from NumPy's own implementations in one and
from the C library in the other, which may differ by an ulp or two; each is widened by
:data:`~verify.interval_ops.TRANSCENDENTAL_ULPS`, so both enclose the true value, but their
bounds (``margin_lo``, a box's split) and so the boxes searched may differ. The verdicts
agree where both decide; a budget may run out after different boxes.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .interval import IntervalFunction
from .interval_ops import _down, _mul, _up

Array = NDArray[np.float64]

_JUMPS = {
    "OP_LT", "OP_LE", "OP_EQ", "OP_NE", "OP_NOT", "OP_AND", "OP_OR", "OP_SIGN",
    "OP_IF_ELSE_ZERO", "OP_FLOOR", "OP_CEIL", "OP_FMOD", "OP_REMAINDER", "OP_COPYSIGN",
    "OP_CONSTPOW", "OP_POW", "OP_ATAN2",
}  # fmt: skip
"""Operations with a jump (comparisons, logic, sign, copysign, if_else, rounding, fmod and
remainder, atan2 across its cut, where its derivative stays finite) or, for powers, a
domain edge with a finite derivative (x^1.5 at 0), where the mean-value theorem does not
hold. sq covers x^2; fabs, fmin and fmax are continuous and kept; tan's poles and the edges
of asin, acos, acosh and atanh make the gradient's enclosure unbounded."""


def centred_form_applies(fn: ca.Function) -> bool:
    """Whether ``fn`` is built only of operations the centred form is sound for: no
    jumps and no fractional-power domain edges (see ``_JUMPS``). A pole or a domain edge
    of sqrt, log or a division makes the gradient's enclosure unbounded, and an unbounded
    centred form is ignored, so those are safe."""
    names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
    return not any(names.get(fn.instruction_id(k)) in _JUMPS for k in range(fn.n_instructions()))


def obstacle_state(index: object) -> ca.SX:
    """The obstacle symbols of a per-obstacle index; an empty column for a state index."""
    model = getattr(index, "obstacle", None)
    return model.state if model is not None else ca.SX.sym("no_obstacle", 0)


def gradient_function(index: Any, margin_fn: ca.Function, kinks: bool = True) -> ca.Function | None:
    """(x, o) -> [d phi / d(x, o), d margin / d(x, o)], or None where the centred form
    does not apply to phi and the margin (the first two outputs of ``margin_fn``).
    ``kinks=False`` differentiates fmin and fmax as CasADi does (see :func:`_kink_form`:
    the margin's gradient is then unbounded wherever a min over controls may switch; kept
    to measure against)."""
    x, o = index.system.state, obstacle_state(index)
    phi_margin = ca.SX(margin_fn(x, o))[:2]
    if not centred_form_applies(ca.Function("phi_margin", [x, o], [phi_margin])):
        return None
    kinked = (
        _kink_form(ca.Function("phi_margin", [x, o], [phi_margin]), [x, o]) if kinks else phi_margin
    )
    grads = ca.jacobian(kinked, ca.vertcat(x, o))  # rows: d phi, d margin
    return ca.Function("certify_gradients", [x, o], [ca.densify(ca.vec(grads.T))])


def splittable(lo: Array, hi: Array) -> NDArray[np.bool_]:
    """Whether each side has a double strictly inside: halving a side at the resolution
    of doubles gives a child equal to its parent, which would be split again forever."""
    mid = 0.5 * (lo + hi)
    return (lo < mid) & (mid < hi)


def _share(glo: Array, ghi: Array, width: Array, r: Array) -> Array:
    """Each side's share of an output's bounds: the largest |gradient| over the box times
    the side's width, over the width ``r`` of the output's bounds (0 where r is 0, NaN
    where the gradient is unknown or the share is inf / inf)."""
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        g = np.maximum(np.abs(glo), np.abs(ghi))
        r = r[:, None]
        out = np.where(r > 0, g * width / np.where(r > 0, r, 1.0), 0.0)
    return np.where(np.isnan(glo) | np.isnan(ghi), np.nan, out)


def _kink_form(fn: ca.Function, inputs: list[ca.SX]) -> ca.SX:
    """``fn``'s single output rebuilt on ``inputs`` with every fmin and fmax written as
    ``(a + b -+ |a - b|) / 2``: the same function, whose derivative CasADi writes as
    ``(da + db -+ sign(a - b) (da - db)) / 2``. Its interval enclosure, with the sign in
    [-1, 1] where a - b may be 0, contains the generalised (Clarke) gradient, which is
    what the mean-value theorem needs at a kink. CasADi's own derivative of fmin,
    ``(a <= b) / ((a <= b) + (b <= a))``, divides by an interval through 0 there, so the
    centred form of every margin with a min over controls was unbounded and ignored."""
    names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
    reg: dict[int, ca.SX] = {}
    out = [ca.SX(0)] * fn.nnz_out(0)
    for k in range(fn.n_instructions()):
        op, ins, outs = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
        name = names.get(op)
        if name == "OP_INPUT":
            reg[outs[0]] = inputs[ins[0]].nz[ins[1]]
        elif name == "OP_OUTPUT":
            out[outs[1]] = reg[ins[0]]
        elif name == "OP_CONST":
            reg[outs[0]] = ca.SX(fn.instruction_constant(k))
        elif name in ("OP_FMIN", "OP_FMAX"):
            a, b = reg[ins[0]], reg[ins[1]]
            gap = ca.fabs(a - b)
            reg[outs[0]] = 0.5 * (a + b - gap) if name == "OP_FMIN" else 0.5 * (a + b + gap)
        elif len(ins) > 1 and ins[1] >= 0:
            reg[outs[0]] = ca.SX.binary(op, reg[ins[0]], reg[ins[1]])
        else:
            reg[outs[0]] = ca.SX.unary(op, reg[ins[0]])
    return ca.vertcat(*out)


def _decided(ohi: Array, n_side: int) -> NDArray[np.bool_]:
    outside = np.any(ohi[:, 3:n_side] < 0, axis=1)
    return outside | (ohi[:, 0] < 0) | ((ohi[:, 1] <= 0) & (ohi[:, 2] <= 0))


class NumpyStep:
    """One step of the branch and bound over a batch of boxes, in NumPy: see
    :meth:`verify.interval_c.CompiledIntervalFunction.step` for what it returns."""

    def __init__(self, fn: ca.Function, grad_fn: ca.Function | None = None) -> None:
        self.ifn = IntervalFunction(fn)
        self.gfn = IntervalFunction(grad_fn) if grad_fn is not None else None
        self.n_in, self.n_out = self.ifn.n_in, self.ifn.n_out
        if self.gfn is not None and (self.gfn.n_in, self.gfn.n_out) != (self.n_in, 2 * self.n_in):
            raise ValueError("the gradient function must give 2 n_in outputs of the same inputs")

    def step(
        self, lo: Array, hi: Array, scale: Array, free: NDArray[np.bool_], phi_only: bool = False
    ) -> tuple[float, dict[str, NDArray]]:
        n = lo.shape[1]
        olo, ohi = self.ifn(lo, hi)
        done = _decided(ohi, self.n_out)
        smear = None
        if self.gfn is not None and not done.all():
            u = np.flatnonzero(~done)
            glo, ghi = self.gfn(lo[u], hi[u])
            c = 0.5 * (lo[u] + hi[u])
            clo, chi = self.ifn(c, c)
            d_lo, d_hi = _down(lo[u] - c), _up(hi[u] - c)
            for k in (0, 1):
                s_lo, s_hi = clo[:, k], chi[:, k]
                for i in range(n):
                    p_lo, p_hi = _mul(glo[:, k * n + i], ghi[:, k * n + i], d_lo[:, i], d_hi[:, i])
                    s_lo, s_hi = _down(s_lo + p_lo), _up(s_hi + p_hi)
                with np.errstate(invalid="ignore"):  # a NaN bound keeps the natural one
                    ohi[u, k] = np.where(s_hi < ohi[u, k], s_hi, ohi[u, k])
                    olo[u, k] = np.where(s_lo > olo[u, k], s_lo, olo[u, k])
            done[u] = _decided(ohi[u], self.n_out)
            # split by what keeps the box open: each side's share of the width of phi's
            # bounds (where the box may straddle phi = 0) plus its share of the margin's
            width = hi[u] - lo[u]
            r0 = np.ones(len(u)) if phi_only else ohi[u, 0] - olo[u, 0]  # phi_only: g * w
            s0 = _share(glo[:, :n], ghi[:, :n], width, r0)
            s1 = (
                np.zeros_like(s0)
                if phi_only
                else _share(glo[:, n:], ghi[:, n:], width, ohi[u, 1] - olo[u, 1])
            )
            straddles = ~(olo[u, 0] >= 0)[:, None] | phi_only
            with np.errstate(invalid="ignore", over="ignore"):
                part = np.where(straddles, s0, 0.0) + s1
                smear = np.full((len(lo), n), np.nan)
                part = np.where(splittable(lo[u], hi[u]), part, 0.0)
                smear[u] = np.where(np.isnan(s0) | np.isnan(s1), np.nan, part)
        volume = float(np.sum(np.prod(np.where(free, (hi - lo) / scale, 1.0), axis=1)[done]))
        index = np.flatnonzero(~done)
        r_lo, r_hi = lo[index], hi[index]
        dim = np.argmax(np.where(splittable(r_lo, r_hi), (r_hi - r_lo) / scale, 0.0), axis=1)
        if smear is not None:
            sm = smear[index]
            ok = np.all(np.isfinite(sm), axis=1) & (sm.max(axis=1, initial=0.0) > 0)
            dim = np.where(ok, np.argmax(np.where(ok[:, None], sm, 0.0), axis=1), dim)
        rows = np.arange(len(index))
        mid = 0.5 * (r_lo[rows, dim] + r_hi[rows, dim])
        left_hi, right_lo = r_hi.copy(), r_lo.copy()
        left_hi[rows, dim], right_lo[rows, dim] = mid, mid
        centre = 0.5 * (r_lo + r_hi)
        return volume, {
            "index": index,
            "lo": r_lo,
            "hi": r_hi,
            "centre": centre,
            "values": self.ifn.point(centre) if len(index) else np.empty((0, self.n_out)),
            "margin_lo": olo[index, 1],
            "left_hi": left_hi,
            "right_lo": right_lo,
        }
