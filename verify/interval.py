"""Sound interval evaluation of a CasADi SX function over many boxes at once.

The function's instruction list is walked once per call; every work register holds
two arrays (lower and upper bounds, one entry per box). Each operation's result is
widened outward by one ulp (two for sqrt, four for the transcendental functions), so the
true value of every expression at every point of a box lies inside the computed
interval despite floating-point rounding. The operations' enclosures are in
:mod:`verify.interval_ops`.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .interval_ops import (
    _MONOTONE,
    TRANSCENDENTAL_ULPS,
    Array,
    _abs_range,
    _add,
    _atan2,
    _copysign,
    _cosh,
    _div,
    _down,
    _fmod,
    _hypot,
    _indicator,
    _monotone,
    _mul,
    _nan_in,
    _pow,
    _sq,
    _sub,
    _tan,
    _trig,
    _truth,
    _undefined,
    _unknown,
    _up,
)


def _complementary(p: tuple, q: tuple) -> bool:  # type: ignore[type-arg]
    """Whether comparisons p and q, each (name, first operand, second operand), are each
    other's negation for numbers: x < y and y <= x, x == y and x != y."""
    (n, a, b), (m, c, d) = p, q
    if {n, m} == {"OP_LT", "OP_LE"}:
        return (a, b) == (d, c)
    return {n, m} == {"OP_EQ", "OP_NE"} and (a, b) in ((c, d), (d, c))


def _if_else_joins(program: list) -> dict[int, tuple[int, int, int | None]]:  # type: ignore[type-arg]
    """The additions that join the two halves of an ``if_else(c, a, b)``: CasADi writes it
    ``(c ? a : 0) + ((!c) ? b : 0)``, whose bounds, where a box straddles the condition,
    hold 0 beside both branches (so a box on the condition's edge could never be decided).
    Maps the addition's position to the positions of the halves (c's first) and a guard;
    the joined bounds are a's, b's or their hull (:func:`_join`). Registers are tracked by
    the instruction that last wrote them, so a reused register is never mistaken.

    Halves written by hand with complementary comparisons, ``(x < y ? a : 0) +
    (y <= x ? b : 0)``, are joined too, but only where the comparison's operands are
    numbers: with a NaN operand both comparisons are false and the sum is 0. The guard is
    then the position of c's comparison, whose operands must have finite bounds for the
    join to hold (an operand that may be NaN has [-inf, inf] or NaN bounds); elsewhere the
    sum is the two halves added. For the logical not the guard is None."""
    writer: dict[int, int] = {}  # register -> position of the instruction that wrote it
    negates: dict[int, int] = {}  # position of a not -> position of its operand's writer
    half: dict[int, int] = {}  # position of an if_else_zero -> its condition's writer
    compares: dict[int, tuple] = {}  # type: ignore[type-arg]  # position -> (name, operands)
    joins: dict[int, tuple[int, int, int | None]] = {}

    def operand(register: int) -> tuple:  # type: ignore[type-arg]
        """A constant by its value (CasADi may write one twice), else by its writer."""
        w = writer[register]
        return ("const", program[w][3]) if program[w][0] == "OP_CONST" else ("at", w)

    for pos, (name, ins, outs, _) in enumerate(program):
        if name == "OP_NOT" and ins[0] in writer:
            negates[pos] = writer[ins[0]]
        elif name in ("OP_LT", "OP_LE", "OP_EQ", "OP_NE") and all(r in writer for r in ins):
            compares[pos] = (name, operand(ins[0]), operand(ins[1]))
        elif name == "OP_IF_ELSE_ZERO" and ins[0] in writer:
            half[pos] = writer[ins[0]]
        elif name == "OP_ADD" and ins[0] in writer and ins[1] in writer:
            p, q = writer[ins[0]], writer[ins[1]]
            for then, other in ((p, q), (q, p)):
                if then not in half or other not in half:
                    continue
                c, not_c = half[then], half[other]
                if negates.get(not_c) == c:
                    joins[pos] = (then, other, None)
                    break
                if c in compares and not_c in compares:
                    if _complementary(compares[c], compares[not_c]):
                        joins[pos] = (then, other, c)
                        break
        for o in outs:
            writer[o] = pos
    return joins


def _join(c_lo: Array, c_hi: Array, a_lo: Array, a_hi: Array, b_lo: Array, b_hi: Array):  # type: ignore[no-untyped-def]
    """``c != 0 ? a : b`` (see :func:`_if_else_joins`): a where c is surely nonzero, b
    where surely 0, else the hull of the two. A NaN bound of c, a or b gives NaN bounds,
    as each half on its own does."""
    surely, never = _truth(c_lo, c_hi)
    lo = np.where(surely, a_lo, np.where(never, b_lo, np.minimum(a_lo, b_lo)))
    hi = np.where(surely, a_hi, np.where(never, b_hi, np.maximum(a_hi, b_hi)))
    return _unknown(_nan_in(c_lo, c_hi, a_lo, a_hi, b_lo, b_hi), lo, hi)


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
        consts: dict[int, float] = {}  # registers holding a constant, for OP_CONSTPOW
        for k in range(fn.n_instructions()):
            op = fn.instruction_id(k)
            name = names.get(op, str(op))
            if name not in _SUPPORTED:
                raise NotImplementedError(
                    f"interval arithmetic does not support CasADi operation {name} "
                    "(erfinv and calls to other functions are the ones it lacks: "
                    "CasADi's erfinv is its own approximation, some 1e-11 off the exact "
                    "value, far beyond the few ulps the bounds allow for); "
                    "rewrite the index without it: arithmetic, powers, sqrt, hypot, exp "
                    "and log (and expm1, log1p), the trigonometric and hyperbolic "
                    "functions and their inverses, atan2, erf, fabs, sign, copysign, "
                    "fmin, fmax, floor, ceil, fmod, remainder, comparisons, logic and "
                    "if_else are read."
                )
            const = fn.instruction_constant(k) if op == ca.OP_CONST else None
            ins, outs = fn.instruction_input(k), fn.instruction_output(k)
            if name == "OP_CONST" and const is not None:
                consts[outs[0]] = float(const)
            elif name == "OP_CONSTPOW":  # its exponent: the exact constant in that register
                const = consts[ins[1]]
            if name != "OP_CONST":
                for o in outs:
                    consts.pop(o, None)
            self._program.append((name, ins, outs, const))
        self._joins = _if_else_joins(self._program)
        self._stashed = {k for join in self._joins.values() for k in join if k is not None}
        self.n_in = int(self._in_offsets[-1])
        self.n_out = int(self._out_offsets[-1])

    def __call__(self, lo: Array, hi: Array) -> tuple[Array, Array]:
        b = lo.shape[0]
        w_lo: dict[int, Array] = {}
        w_hi: dict[int, Array] = {}
        out_lo, out_hi = np.zeros((b, self.n_out)), np.zeros((b, self.n_out))
        stash: dict[int, tuple[Array, ...]] = {}  # the operands of an if_else's two halves
        for pos, (name, ins, outs, const) in enumerate(self._program):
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
            if pos in self._joins:
                then, other, guard = self._joins[pos]
                lo_, hi_ = _join(*stash[then], *stash[other][2:])
                if guard is not None:  # hand-written halves: joined where both are numbers
                    sums = _apply(
                        name, (w_lo[ins[0]], w_hi[ins[0]]), (w_lo[ins[1]], w_hi[ins[1]]), None
                    )
                    numbers = np.all(np.isfinite(np.stack(stash[guard])), axis=0)
                    lo_, hi_ = np.where(numbers, lo_, sums[0]), np.where(numbers, hi_, sums[1])
                w_lo[outs[0]], w_hi[outs[0]] = _settled(lo_, hi_)
                continue
            x = (w_lo[ins[0]], w_hi[ins[0]])
            y = (w_lo[ins[1]], w_hi[ins[1]]) if len(ins) > 1 and ins[1] >= 0 else None
            if pos in self._stashed:
                assert y is not None
                stash[pos] = (*x, *y)
            w_lo[outs[0]], w_hi[outs[0]] = _settled(*_apply(name, x, y, const))
        return out_lo, out_hi

    def point(self, x: Array) -> Array:
        """The function at each row of ``x`` (B, n_in), through CasADi, as (B, n_out)."""
        offsets = self._in_offsets
        cols = [x[:, a:b].T for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
        res = self.fn.map(len(x))(*cols)
        outs = res if isinstance(res, (list, tuple)) else [res]
        return np.asarray(ca.vertcat(*outs)).T.reshape(len(x), -1)


def _settled(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Both bounds NaN where either is: a result is an interval or unknown, never half of
    one (the rule of :mod:`verify.interval_ops`, kept for every operation in one place)."""
    return _unknown(_nan_in(lo, hi), lo, hi)


def _apply(
    name: str, x: tuple[Array, Array], y: tuple[Array, Array] | None, const: float | None
) -> tuple[Array, Array]:
    a, b = x
    if name in ("OP_ASSIGN", "OP_PRINTME"):  # printme(x, tag) is x (it prints x when run)
        return a, b
    if name == "OP_NEG":
        return -b, -a
    if name == "OP_TWICE":
        return 2 * a, 2 * b  # exact
    if name == "OP_SQ":
        return _sq(a, b)
    if name == "OP_SQRT":  # undefined below 0
        with np.errstate(invalid="ignore"):
            lo = np.maximum(_down(np.sqrt(np.maximum(a, 0.0)), 2), 0.0)
            hi = _up(np.sqrt(np.maximum(b, 0.0)), 2)
            return _undefined((a < 0) | _nan_in(a, b), lo, hi)
    if name == "OP_FABS":
        lo = np.where(a >= 0, a, np.where(b <= 0, -b, 0.0))
        return _unknown(_nan_in(a, b), lo, np.maximum(np.abs(a), np.abs(b)))
    if name == "OP_SIGN":
        return np.sign(a), np.sign(b)
    if name == "OP_EXP":  # inf beyond the doubles: a value the filter gets too
        with np.errstate(over="ignore"):
            return _down(np.exp(a), TRANSCENDENTAL_ULPS), _up(np.exp(b), TRANSCENDENTAL_ULPS)
    if name == "OP_LOG":  # undefined (or -inf) at and below 0
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = _down(np.log(np.maximum(a, 0.0)), TRANSCENDENTAL_ULPS)
            hi = _up(np.log(np.maximum(b, 0.0)), TRANSCENDENTAL_ULPS)
            return _undefined((a <= 0) | _nan_in(a, b), lo, hi)
    if name == "OP_SIN":
        return _trig(a, b, np.sin, np.pi / 2)
    if name == "OP_COS":
        return _trig(a, b, np.cos, 0.0)
    if name == "OP_INV":
        return _div(np.ones_like(a), np.ones_like(b), a, b)
    if name in _MONOTONE:
        return _monotone(name, a, b)
    if name == "OP_TAN":
        return _tan(a, b)
    if name == "OP_COSH":
        return _cosh(a, b)
    if name in ("OP_FLOOR", "OP_CEIL"):  # exact, increasing
        fn = np.floor if name == "OP_FLOOR" else np.ceil
        return _unknown(_nan_in(a, b), fn(a), fn(b))
    if name == "OP_NOT":  # indicator of x == 0
        surely, never = _truth(a, b)
        return _indicator(never, surely, _nan_in(a, b))
    assert y is not None, name
    c, d = y
    if name == "OP_ADD":
        return _add(a, b, c, d)
    if name == "OP_SUB":
        return _sub(a, b, c, d)
    if name == "OP_MUL":
        return _mul(a, b, c, d)
    if name == "OP_DIV":
        return _div(a, b, c, d)
    if name == "OP_FMIN":
        return np.minimum(a, c), np.minimum(b, d)
    if name == "OP_FMAX":
        return np.maximum(a, c), np.maximum(b, d)
    if name == "OP_ATAN2":
        return _atan2(a, b, c, d)
    if name == "OP_HYPOT":
        return _hypot(a, b, c, d)
    if name == "OP_COPYSIGN":
        return _copysign(a, b, c, d)
    if name in ("OP_FMOD", "OP_REMAINDER"):
        return _fmod(a, b, c, d, nearest=name == "OP_REMAINDER")
    if name == "OP_POW":
        return _pow(a, b, c, d)
    if name in ("OP_AND", "OP_OR"):  # C's && and ||: nonzero is true, the result 0 or 1
        (x_sure, x_never), (y_sure, y_never) = _truth(a, b), _truth(c, d)
        if name == "OP_AND":
            sure, never = x_sure & y_sure, x_never | y_never
        else:
            sure, never = x_sure | y_sure, x_never & y_never
        return _indicator(sure, never, _nan_in(a, b, c, d))
    if name in ("OP_EQ", "OP_NE"):
        same = (a == b) & (c == d) & (a == c)  # two equal points: surely equal
        apart = (b < c) | (d < a)  # disjoint: surely not equal
        sure, never = (same, apart) if name == "OP_EQ" else (apart, same)
        return _indicator(sure, never, _nan_in(a, b, c, d))
    if name in ("OP_LT", "OP_LE"):  # indicator: 1 surely true, 0 surely false, else [0, 1]
        strict = name == "OP_LT"
        sure = (b < c) if strict else (b <= c)
        never = (a >= d) if strict else (a > d)
        return _indicator(sure, never, _nan_in(a, b, c, d))
    if name == "OP_IF_ELSE_ZERO":  # c != 0 ? y : 0, with x the condition
        cond_sure = (a > 0) | (b < 0)
        cond_never = (a == 0) & (b == 0)
        lo = np.where(cond_never, 0.0, np.where(cond_sure, c, np.minimum(c, 0.0)))
        hi = np.where(cond_never, 0.0, np.where(cond_sure, d, np.maximum(d, 0.0)))
        return _unknown(_nan_in(a, b, c, d), lo, hi)
    if name == "OP_CONSTPOW":
        assert const is not None  # the exponent: the exact constant (see IntervalFunction)
        n = float(const)
        if not math.isfinite(n):  # x^nan is NaN; x^inf jumps between 0, 1 and inf
            return _undefined(np.ones_like(a, bool), a, b)
        if n == 0:
            return np.ones_like(a), np.ones_like(a)
        if n < 0:  # x^n = 1 / x^|n|, sound through the division (unbounded across 0)
            p_lo, p_hi = _apply(name, x, (np.full_like(c, -n), np.full_like(d, -n)), -n)
            return _div(np.ones_like(a), np.ones_like(a), p_lo, p_hi)
        bad = _nan_in(a, b)
        with np.errstate(invalid="ignore", over="ignore"):
            if n == round(n) and int(n) % 2 == 0:  # even: a function of |x|
                m_lo, m_hi = _abs_range(a, b)
                return _unknown(bad, np.maximum(_down(m_lo**n, 4), 0.0), _up(m_hi**n, 4))
            if n == round(n):  # odd: increasing
                return _unknown(bad, _down(a**n, 4), _up(b**n, 4))
            lo = _down(np.maximum(a, 0.0) ** n, 4)  # defined for x >= 0 only
            return _undefined((a < 0) | bad, lo, _up(np.maximum(b, 0.0) ** n, 4))
    raise AssertionError(name)


_SUPPORTED = {
    "OP_INPUT",
    "OP_OUTPUT",
    "OP_CONST",
    "OP_ASSIGN",
    "OP_PRINTME",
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
    "OP_NOT",
    "OP_AND",
    "OP_OR",
    "OP_EQ",
    "OP_NE",
    "OP_TAN",
    "OP_ATAN2",
    "OP_COSH",
    "OP_HYPOT",
    "OP_FLOOR",
    "OP_CEIL",
    "OP_COPYSIGN",
    "OP_FMOD",
    "OP_REMAINDER",
    "OP_POW",
    *_MONOTONE,
}
