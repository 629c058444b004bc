"""Sound interval evaluation of a CasADi SX function over many boxes at once.

The function's instruction list is walked once per call; every work register holds
two arrays (lower and upper bounds, one entry per box). Each operation's result is
widened outward by one ulp (two for sqrt, four for the transcendental functions), so the
true value of every expression at every point of a box lies inside the computed
interval despite floating-point rounding.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
_INF = np.inf


def _down(x: Array, ulps: int = 1) -> Array:
    for _ in range(ulps):
        x = np.nextafter(x, -_INF)
    return x


def _up(x: Array, ulps: int = 1) -> Array:
    for _ in range(ulps):
        x = np.nextafter(x, _INF)
    return x


def _mul(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    with np.errstate(invalid="ignore", over="ignore"):
        p = np.stack([a * c, a * d, b * c, b * d])
    p = np.where(np.isnan(p), 0.0, p)  # 0 * inf: the factor 0 is exact
    return _down(p.min(axis=0)), _up(p.max(axis=0))


def _div(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    through_zero = (c <= 0.0) & (d >= 0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # inf is sound
        q = np.stack([a / c, a / d, b / c, b / d])
    q = np.where(np.isnan(q), 0.0, q)
    lo, hi = _down(q.min(axis=0)), _up(q.max(axis=0))
    return np.where(through_zero, -_INF, lo), np.where(through_zero, _INF, hi)


def _sq(a: Array, b: Array) -> tuple[Array, Array]:
    aa, bb = a * a, b * b
    lo = np.where(a >= 0, aa, np.where(b <= 0, bb, 0.0))
    hi = np.where(a >= 0, bb, np.where(b <= 0, aa, np.maximum(aa, bb)))
    return _down(lo), _up(hi)


TRANSCENDENTAL_ULPS = 4
"""Widening after sin, cos, exp, log and non-integer powers (NumPy's vectorised versions
are accurate to a few ulps, not correctly rounded)."""


def _trig(a: Array, b: Array, fn, phase: float) -> tuple[Array, Array]:  # type: ignore[no-untyped-def]
    """fn (sin or cos) over [a, b]: endpoint values, widened, and +-1 where an extremum
    ``phase + k pi`` lies inside (found with a margin, so rounding cannot hide one)."""
    lo = _down(np.minimum(fn(a), fn(b)), TRANSCENDENTAL_ULPS)
    hi = _up(np.maximum(fn(a), fn(b)), TRANSCENDENTAL_ULPS)
    k_lo = np.ceil((a - phase) / np.pi - 1e-9)
    k_hi = np.floor((b - phase) / np.pi + 1e-9)
    has = k_hi >= k_lo
    maxima = has & ((np.mod(k_lo, 2) == 0) | (k_hi > k_lo))  # fn = +1 at even k
    minima = has & ((np.mod(k_lo, 2) == 1) | (k_hi > k_lo))
    wide = (b - a) >= 2 * np.pi
    hi = np.where(maxima | wide, 1.0, np.minimum(hi, 1.0))
    lo = np.where(minima | wide, -1.0, np.maximum(lo, -1.0))
    return lo, hi


class IntervalFunction:
    """Evaluate ``fn`` (an SX ``casadi.Function``) over boxes.

    Call with ``lo``/``hi`` arrays of shape (B, n_in_total) — the inputs stacked in
    order — and get ``(lo, hi)`` arrays of shape (B, n_out_total).
    """

    def __init__(self, fn: ca.Function) -> None:
        if not fn.is_a("SXFunction"):
            raise TypeError("IntervalFunction needs an SX casadi.Function (use casadi.SX).")
        self.fn = fn
        self._in_offsets = np.cumsum([0] + [fn.nnz_in(i) for i in range(fn.n_in())])
        self._out_offsets = np.cumsum([0] + [fn.nnz_out(i) for i in range(fn.n_out())])
        names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}
        self._program = []
        for k in range(fn.n_instructions()):
            op = fn.instruction_id(k)
            name = names.get(op, str(op))
            if name not in _SUPPORTED:
                raise NotImplementedError(
                    f"interval arithmetic does not support CasADi operation {name} yet; "
                    "rewrite the index with + - * / sq sqrt sin cos exp log fabs fmin fmax "
                    "sign, comparisons (< <=), if_else or constant powers."
                )
            const = fn.instruction_constant(k) if op == ca.OP_CONST else None
            self._program.append((name, fn.instruction_input(k), fn.instruction_output(k), const))
        self.n_in = int(self._in_offsets[-1])
        self.n_out = int(self._out_offsets[-1])

    def __call__(self, lo: Array, hi: Array) -> tuple[Array, Array]:
        b = lo.shape[0]
        w_lo: dict[int, Array] = {}
        w_hi: dict[int, Array] = {}
        out_lo, out_hi = np.zeros((b, self.n_out)), np.zeros((b, self.n_out))
        for name, ins, outs, const in self._program:
            if name == "OP_INPUT":
                col = self._in_offsets[ins[0]] + ins[1]
                w_lo[outs[0]], w_hi[outs[0]] = lo[:, col], hi[:, col]
                continue
            if name == "OP_OUTPUT":
                col = self._out_offsets[outs[0]] + outs[1]
                out_lo[:, col], out_hi[:, col] = w_lo[ins[0]], w_hi[ins[0]]
                continue
            if name == "OP_CONST":
                w_lo[outs[0]] = np.full(b, const)
                w_hi[outs[0]] = np.full(b, const)
                continue
            x = (w_lo[ins[0]], w_hi[ins[0]])
            y = (w_lo[ins[1]], w_hi[ins[1]]) if len(ins) > 1 and ins[1] >= 0 else None
            w_lo[outs[0]], w_hi[outs[0]] = _apply(name, x, y, const)
        return out_lo, out_hi

    def point(self, x: Array) -> Array:
        """The function at each row of ``x`` (B, n_in), through CasADi, as (B, n_out)."""
        offsets = self._in_offsets
        cols = [x[:, a:b].T for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
        res = self.fn.map(len(x))(*cols)
        outs = res if isinstance(res, (list, tuple)) else [res]
        return np.asarray(ca.vertcat(*outs)).T.reshape(len(x), -1)


def _apply(
    name: str, x: tuple[Array, Array], y: tuple[Array, Array] | None, const: float | None
) -> tuple[Array, Array]:
    a, b = x
    if name == "OP_ASSIGN":
        return a, b
    if name == "OP_NEG":
        return -b, -a
    if name == "OP_TWICE":
        return 2 * a, 2 * b  # exact
    if name == "OP_SQ":
        return _sq(a, b)
    if name == "OP_SQRT":
        return _down(np.sqrt(np.maximum(a, 0.0)), 2), _up(np.sqrt(np.maximum(b, 0.0)), 2)
    if name == "OP_FABS":
        lo = np.where(a >= 0, a, np.where(b <= 0, -b, 0.0))
        return lo, np.maximum(np.abs(a), np.abs(b))
    if name == "OP_SIGN":
        return np.sign(a), np.sign(b)
    if name == "OP_EXP":
        return _down(np.exp(a), TRANSCENDENTAL_ULPS), _up(np.exp(b), TRANSCENDENTAL_ULPS)
    if name == "OP_LOG":
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = _down(np.log(np.maximum(a, 0.0)), TRANSCENDENTAL_ULPS)
            return lo, _up(np.log(b), TRANSCENDENTAL_ULPS)
    if name == "OP_SIN":
        return _trig(a, b, np.sin, np.pi / 2)
    if name == "OP_COS":
        return _trig(a, b, np.cos, 0.0)
    if name == "OP_INV":
        return _div(np.ones_like(a), np.ones_like(b), a, b)
    assert y is not None, name
    c, d = y
    if name == "OP_ADD":
        return _down(a + c), _up(b + d)
    if name == "OP_SUB":
        return _down(a - d), _up(b - c)
    if name == "OP_MUL":
        return _mul(a, b, c, d)
    if name == "OP_DIV":
        return _div(a, b, c, d)
    if name == "OP_FMIN":
        return np.minimum(a, c), np.minimum(b, d)
    if name == "OP_FMAX":
        return np.maximum(a, c), np.maximum(b, d)
    if name in ("OP_LT", "OP_LE"):  # indicator: 1 surely true, 0 surely false, else [0, 1]
        strict = name == "OP_LT"
        sure = (b < c) if strict else (b <= c)
        never = (a >= d) if strict else (a > d)
        return np.where(sure, 1.0, 0.0), np.where(never, 0.0, 1.0)
    if name == "OP_IF_ELSE_ZERO":  # c != 0 ? y : 0, with x the condition
        cond_sure = (a > 0) | (b < 0)
        cond_never = (a == 0) & (b == 0)
        lo = np.where(cond_never, 0.0, np.where(cond_sure, c, np.minimum(c, 0.0)))
        hi = np.where(cond_never, 0.0, np.where(cond_sure, d, np.maximum(d, 0.0)))
        return lo, hi
    if name == "OP_CONSTPOW":
        n = float(c[0])  # the exponent is a constant: c == d
        if n == 0:
            return np.ones_like(a), np.ones_like(a)
        if n < 0:  # x^n = 1 / x^|n|, sound through the division (unbounded across 0)
            p_lo, p_hi = _apply(name, x, (np.full_like(c, -n), np.full_like(d, -n)), const)
            return _div(np.ones_like(a), np.ones_like(a), p_lo, p_hi)
        with np.errstate(invalid="ignore"):
            if n == round(n) and int(n) % 2 == 0:  # even: a function of |x|
                m_lo = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(np.abs(a), np.abs(b)))
                m_hi = np.maximum(np.abs(a), np.abs(b))
                return _down(m_lo**n, 4), _up(m_hi**n, 4)
            if n == round(n):  # odd: increasing
                return _down(a**n, 4), _up(b**n, 4)
            return _down(np.maximum(a, 0.0) ** n, 4), _up(b**n, 4)  # defined for x >= 0
    raise AssertionError(name)


_SUPPORTED = {
    "OP_INPUT",
    "OP_OUTPUT",
    "OP_CONST",
    "OP_ASSIGN",
    "OP_NEG",
    "OP_TWICE",
    "OP_SQ",
    "OP_SQRT",
    "OP_FABS",
    "OP_SIGN",
    "OP_EXP",
    "OP_LOG",
    "OP_SIN",
    "OP_COS",
    "OP_INV",
    "OP_ADD",
    "OP_SUB",
    "OP_MUL",
    "OP_DIV",
    "OP_FMIN",
    "OP_FMAX",
    "OP_CONSTPOW",
    "OP_LT",
    "OP_LE",
    "OP_IF_ELSE_ZERO",
}
