"""Sound interval evaluation of a CasADi SX function over many boxes at once.

The function's instruction list is walked once per call; every work register holds
two arrays (lower and upper bounds, one entry per box). Each operation's result is
widened outward by one ulp (two for sqrt, four for the transcendental functions), so the
true value of every expression at every point of a box lies inside the computed
interval despite floating-point rounding.
"""

from __future__ import annotations

import math
from collections.abc import Callable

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


def _nan_in(*bounds: Array) -> NDArray[np.bool_]:
    """Where any operand bound is NaN: the operand is unknown (possibly undefined)."""
    bad = np.isnan(bounds[0])
    for x in bounds[1:]:
        bad = bad | np.isnan(x)
    return bad


def _unknown(bad: NDArray[np.bool_], lo: Array, hi: Array) -> tuple[Array, Array]:
    """NaN bounds where ``bad``: an unknown operand gives an unknown result, never a
    number (a box with a NaN bound is never decided). The rule everywhere: NaN never
    becomes a number, and an operation that can leave its domain on its operand's
    interval (sqrt or a fractional power below 0, log at or below 0, a division through
    0) gives [-inf, inf] (:func:`_anything`): the filter gets inf or NaN there, and fmin,
    fmax and comparisons turn NaN into other numbers (C's fmin(NaN, 1) is 1)."""
    return np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)


def _mul(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    with np.errstate(invalid="ignore", over="ignore"):
        p = np.stack([a * c, a * d, b * c, b * d])
    p = np.where(np.isnan(p), 0.0, p)  # 0 * inf of finite operands: the factor 0 is exact
    return _unknown(_nan_in(a, b, c, d), _down(p.min(axis=0)), _up(p.max(axis=0)))


def _div(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    through_zero = (c <= 0.0) & (d >= 0.0)  # x / 0 is +-inf or NaN for the filter: anything
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        q = np.stack([a / c, a / d, b / c, b / d])
    q = np.where(np.isnan(q), 0.0, q)
    lo, hi = _down(q.min(axis=0)), _up(q.max(axis=0))
    lo, hi = np.where(through_zero, -_INF, lo), np.where(through_zero, _INF, hi)
    return _unknown(_nan_in(a, b, c, d), lo, hi)


def _anything(where: NDArray[np.bool_], lo: Array, hi: Array) -> tuple[Array, Array]:
    """[-inf, inf] where an operation can leave its domain: the filter gets NaN there, which
    fmin, fmax and comparisons turn into other numbers, so the result may be anything."""
    return np.where(where, -_INF, lo), np.where(where, _INF, hi)


def _abs_range(a: Array, b: Array) -> tuple[Array, Array]:
    """The smallest and the largest |x| over [a, b]."""
    m_lo = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(np.abs(a), np.abs(b)))
    return m_lo, np.maximum(np.abs(a), np.abs(b))


def _indicator(sure: NDArray[np.bool_], never: NDArray[np.bool_], bad: NDArray[np.bool_]):  # type: ignore[no-untyped-def]
    """The bounds of a 0/1 result: 1 where surely true, 0 where surely false, else [0, 1];
    NaN where an operand is unknown."""
    return _unknown(bad, np.where(sure, 1.0, 0.0), np.where(never, 0.0, 1.0))


def _multiples(a: Array, b: Array, phase: float) -> tuple[Array, Array]:
    """The first and last k with ``phase + k pi`` in [a, b], found with a margin so that
    rounding cannot hide one (none where the last is below the first)."""
    return np.ceil((a - phase) / np.pi - 1e-9), np.floor((b - phase) / np.pi + 1e-9)


def _sq(a: Array, b: Array) -> tuple[Array, Array]:
    aa, bb = a * a, b * b
    lo = np.where(a >= 0, aa, np.where(b <= 0, bb, 0.0))
    hi = np.where(a >= 0, bb, np.where(b <= 0, aa, np.maximum(aa, bb)))
    return _unknown(_nan_in(a, b), np.maximum(_down(lo), 0.0), _up(hi))  # a square is >= 0


TRIG_EXACT_BELOW = 2.0**20
"""|x| up to which sin and cos bounds locate their extrema from x / pi (its rounding
error stays far below the 1e-9 margin); beyond it the bounds are [-1, 1]."""


TRANSCENDENTAL_ULPS = 4
"""Widening after the transcendental functions and non-integer powers. NumPy's vectorised
versions and the C library are accurate to a few ulps, not correctly rounded: against
mpmath, on 10,000 arguments each, every function used here was within 2
(``benchmarks/libm_accuracy.py``; ``tests/test_benchmarks.py`` checks a sample)."""


def _trig(a: Array, b: Array, fn, phase: float) -> tuple[Array, Array]:  # type: ignore[no-untyped-def]
    """fn (sin or cos) over [a, b]: endpoint values, widened, and +-1 where an extremum
    ``phase + k pi`` lies inside (found with a margin, so rounding cannot hide one)."""
    lo = _down(np.minimum(fn(a), fn(b)), TRANSCENDENTAL_ULPS)
    hi = _up(np.maximum(fn(a), fn(b)), TRANSCENDENTAL_ULPS)
    k_lo, k_hi = _multiples(a, b, phase)
    has = k_hi >= k_lo
    maxima = has & ((np.mod(k_lo, 2) == 0) | (k_hi > k_lo))  # fn = +1 at even k
    minima = has & ((np.mod(k_lo, 2) == 1) | (k_hi > k_lo))
    far = np.maximum(np.abs(a), np.abs(b)) > TRIG_EXACT_BELOW  # x / pi too coarse there
    wide = ((b - a) >= 2 * np.pi) | far
    hi = np.where(maxima | wide, 1.0, np.minimum(hi, 1.0))
    lo = np.where(minima | wide, -1.0, np.maximum(lo, -1.0))
    return _unknown(_nan_in(a, b), lo, hi)


_MONOTONE: dict[str, tuple[Callable[[Array], Array], bool, float, float]] = {
    "OP_TANH": (np.tanh, True, -1.0, 1.0),
    "OP_ATAN": (np.arctan, True, -_INF, _INF),
    "OP_ASIN": (np.arcsin, True, -_INF, _INF),
    "OP_ACOS": (np.arccos, False, 0.0, _INF),
    "OP_SINH": (np.sinh, True, -_INF, _INF),
    "OP_EXPM1": (np.expm1, True, -1.0, _INF),
    "OP_LOG1P": (np.log1p, True, -_INF, _INF),
    "OP_ASINH": (np.arcsinh, True, -_INF, _INF),
    "OP_ACOSH": (np.arccosh, True, 0.0, _INF),
    "OP_ATANH": (np.arctanh, True, -_INF, _INF),
    "OP_ERF": (np.vectorize(math.erf, otypes=[float]), True, -1.0, 1.0),  # NumPy has no erf
}
"""Monotone functions: (the function, increasing, a floor and a ceiling on the result)."""

_OUTSIDE = {
    "OP_ASIN": lambda a, b: (a < -1.0) | (b > 1.0),  # NaN outside [-1, 1]
    "OP_ACOS": lambda a, b: (a < -1.0) | (b > 1.0),
    "OP_LOG1P": lambda a, b: a <= -1.0,  # -inf at -1, NaN below
    "OP_ACOSH": lambda a, b: a < 1.0,  # NaN below 1
    "OP_ATANH": lambda a, b: (a <= -1.0) | (b >= 1.0),  # +-inf at +-1, NaN beyond
}
"""Where a box may leave a monotone function's domain: its result may be anything there."""


def _monotone(name: str, a: Array, b: Array) -> tuple[Array, Array]:
    fn, increasing, floor, ceiling = _MONOTONE[name]
    first, last = (a, b) if increasing else (b, a)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        lo = np.maximum(_down(fn(first), TRANSCENDENTAL_ULPS), floor)
        hi = np.minimum(_up(fn(last), TRANSCENDENTAL_ULPS), ceiling)
    if name in _OUTSIDE:
        lo, hi = _anything(_OUTSIDE[name](a, b), lo, hi)
    return _unknown(_nan_in(a, b), lo, hi)


def _cosh(a: Array, b: Array) -> tuple[Array, Array]:
    """cosh over [a, b]: a function of |x|, at least 1."""
    m_lo, m_hi = _abs_range(a, b)
    with np.errstate(over="ignore"):
        lo = np.maximum(_down(np.cosh(m_lo), TRANSCENDENTAL_ULPS), 1.0)
        hi = _up(np.cosh(m_hi), TRANSCENDENTAL_ULPS)
    return _unknown(_nan_in(a, b), lo, hi)


def _hypot(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    """hypot(x, y) = sqrt(x^2 + y^2), increasing in |x| and in |y|."""
    (x_lo, x_hi), (y_lo, y_hi) = _abs_range(a, b), _abs_range(c, d)
    lo = np.maximum(_down(np.hypot(x_lo, y_lo), TRANSCENDENTAL_ULPS), 0.0)
    return _unknown(_nan_in(a, b, c, d), lo, _up(np.hypot(x_hi, y_hi), TRANSCENDENTAL_ULPS))


def _tan(a: Array, b: Array) -> tuple[Array, Array]:
    """tan over [a, b]: increasing between its poles ``pi / 2 + k pi``; [-inf, inf] where
    a pole may lie inside (found with a margin, as :func:`_trig` finds extrema)."""
    k_lo, k_hi = _multiples(a, b, np.pi / 2)
    far = np.maximum(np.abs(a), np.abs(b)) > TRIG_EXACT_BELOW
    with np.errstate(invalid="ignore"):
        lo = _down(np.tan(a), TRANSCENDENTAL_ULPS)
        hi = _up(np.tan(b), TRANSCENDENTAL_ULPS)
    lo, hi = _anything((k_hi >= k_lo) | far, lo, hi)
    return _unknown(_nan_in(a, b), lo, hi)


def _truth(a: Array, b: Array) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Where a value in [a, b] is surely nonzero (C's true) and where surely 0 (false)."""
    return (a > 0) | (b < 0), (a == 0) & (b == 0)


def _atan2(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    """atan2(y, x) for y in [a, b], x in [c, d]. Where the box holds the origin or crosses
    the cut (x <= 0, y = 0, where -0.0 gives -pi and +0.0 gives pi) the result is
    [-pi, pi]; elsewhere the angle is continuous on the box and, the box being convex
    and free of the origin, takes its extremes at the corners."""
    with np.errstate(invalid="ignore"):
        p = np.stack([np.arctan2(a, c), np.arctan2(a, d), np.arctan2(b, c), np.arctan2(b, d)])
    lo = _down(p.min(axis=0), TRANSCENDENTAL_ULPS)
    hi = _up(p.max(axis=0), TRANSCENDENTAL_ULPS)
    cut = (c <= 0) & (a <= 0) & (b >= 0)
    lo = np.where(cut, _down(np.full_like(a, -np.pi), TRANSCENDENTAL_ULPS), lo)
    hi = np.where(cut, _up(np.full_like(a, np.pi), TRANSCENDENTAL_ULPS), hi)
    return _unknown(_nan_in(a, b, c, d), lo, hi)


def _copysign(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    """copysign(x, y): |x| with y's sign bit, exact. Only y surely > 0 or < 0 fixes the
    sign: a bound of 0 may be -0.0, which makes the result negative."""
    m_lo, m_hi = _abs_range(a, b)
    lo, hi = np.where(c > 0, m_lo, -m_hi), np.where(d < 0, -m_lo, m_hi)
    return _unknown(_nan_in(a, b, c, d), lo, hi)


def _ieee_remainder(x: float, y: float) -> float:
    """C's remainder (NumPy's is Python's %): NaN for y = 0 or infinite x, as in C."""
    try:
        return math.remainder(x, y)
    except ValueError:
        return math.nan


_REMAINDER = np.vectorize(_ieee_remainder, otypes=[float])

BRANCH_BELOW = 2.0**40
"""|x| / |y| below which fmod and remainder tell, from their values at a box's ends, whether
it lies on one branch (the rounding error of that test stays below |y| / 1000)."""


def _fmod(a: Array, b: Array, c: Array, d: Array, nearest: bool) -> tuple[Array, Array]:
    """C's fmod(x, y) (x's sign, |r| < |y|) or, ``nearest``, remainder(x, y) (|r| <= |y| / 2),
    both exact and at most |x| in size; x itself where |x| is below those bounds for every
    y. For a point y (a constant period) and a box on one branch, r = x - n y with one n,
    so its range is exactly [r(a), r(b)]: the box is on one branch where
    (b - a) - (r(b) - r(a)), which is (n(b) - n(a)) y, is below |y| / 2. NaN for y = 0 or
    infinite x: [-inf, inf] where the box may hold either."""
    (_, x_hi), (y_lo, y_hi) = _abs_range(a, b), _abs_range(c, d)
    with np.errstate(over="ignore", invalid="ignore"):
        if nearest:
            size = np.minimum(_up(0.5 * y_hi), x_hi)
            lo, hi = -size, size
            same = 2.0 * x_hi <= y_lo  # ties round to the even quotient, 0
        else:
            lo = np.where(a >= 0, 0.0, np.maximum(a, -y_hi))
            hi = np.where(b <= 0, 0.0, np.minimum(b, y_hi))
            same = x_hi < y_lo
        lo, hi = np.where(same, a, lo), np.where(same, b, hi)
        r_a, r_b = (
            (_REMAINDER(a, c), _REMAINDER(b, c)) if nearest else (np.fmod(a, c), np.fmod(b, c))
        )
        one = (c == d) & (x_hi < BRANCH_BELOW * y_lo) & (np.abs((b - a) - (r_b - r_a)) < 0.5 * y_lo)
    lo, hi = np.where(one, r_a, lo), np.where(one, r_b, hi)
    lo, hi = _anything((y_lo == 0) | np.isinf(x_hi), lo, hi)
    return _unknown(_nan_in(a, b, c, d), lo, hi)


def _pow(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    """x^y with y a variable: exp(y log x) for x > 0, each step enclosed; [-inf, inf]
    where x may be <= 0 (C's pow is NaN there for a fractional y, inf at 0 for y < 0)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        log_lo = _down(np.log(np.maximum(a, 0.0)), TRANSCENDENTAL_ULPS)
        log_hi = _up(np.log(np.maximum(b, 0.0)), TRANSCENDENTAL_ULPS)
        e_lo, e_hi = _mul(log_lo, log_hi, c, d)
        lo = np.maximum(_down(np.exp(e_lo), TRANSCENDENTAL_ULPS), 0.0)
        hi = _up(np.exp(e_hi), TRANSCENDENTAL_ULPS)
    lo, hi = _anything(a <= 0, lo, hi)
    return _unknown(_nan_in(a, b, c, d), lo, hi)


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
                w_lo[outs[0]], w_hi[outs[0]] = lo_, hi_
                continue
            x = (w_lo[ins[0]], w_hi[ins[0]])
            y = (w_lo[ins[1]], w_hi[ins[1]]) if len(ins) > 1 and ins[1] >= 0 else None
            if pos in self._stashed:
                assert y is not None
                stash[pos] = (*x, *y)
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
            lo, hi = _anything(a < 0, lo, _up(np.sqrt(np.maximum(b, 0.0)), 2))
            return _unknown(_nan_in(a, b), lo, hi)
    if name == "OP_FABS":
        lo = np.where(a >= 0, a, np.where(b <= 0, -b, 0.0))
        return _unknown(_nan_in(a, b), lo, np.maximum(np.abs(a), np.abs(b)))
    if name == "OP_SIGN":
        return np.sign(a), np.sign(b)
    if name == "OP_EXP":
        return _down(np.exp(a), TRANSCENDENTAL_ULPS), _up(np.exp(b), TRANSCENDENTAL_ULPS)
    if name == "OP_LOG":  # undefined (or -inf) at and below 0
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = _down(np.log(np.maximum(a, 0.0)), TRANSCENDENTAL_ULPS)
            lo, hi = _anything(a <= 0, lo, _up(np.log(np.maximum(b, 0.0)), TRANSCENDENTAL_ULPS))
            return _unknown(_nan_in(a, b), lo, hi)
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
    if name == "OP_ADD":  # a sum of nonnegatives stays >= 0 (a square's norm under sqrt)
        lo = _down(a + c)
        return np.where((a >= 0) & (c >= 0), np.maximum(lo, 0.0), lo), _up(b + d)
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
            return _unknown(_nan_in(a, b), *_anything(np.ones_like(a, bool), a, b))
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
            lo, hi = _anything(a < 0, lo, _up(np.maximum(b, 0.0) ** n, 4))
            return _unknown(bad, lo, hi)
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
