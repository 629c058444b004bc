"""The interval enclosure of each CasADi operation, over many boxes at once.

Each function takes the lower and upper bounds of its operands (arrays, one entry per box)
and returns the bounds of the result, rounded outward by whole ulps (one for arithmetic,
two for sqrt, ``TRANSCENDENTAL_ULPS`` for the transcendental functions).

One rule makes them sound where a value may be undefined: bounds are over the extended
reals (an infinite bound means the value may be infinite, as 1 / 0 is), and wherever the
operation may give NaN on its operands' intervals (sqrt or a fractional power below 0, log
at or below 0, 0 / 0, 0 * inf, inf - inf, sin of inf, fmod by 0, asin beyond 1...) the
result is *unknown*: NaN bounds, which every operation passes on as NaN bounds. A finite
range never stands for a value that may be NaN, since the filter's own arithmetic turns
NaN into numbers (C's fmin(NaN, 1) is 1, a comparison with NaN is false), so no bounded
operation (tanh, sin, erf, sign, floor, a comparison, a factor 0) may make one from it. A
box with an unknown bound is never decided.
:mod:`verify.interval` walks a function's instructions over them; ``csrc/interval.c`` is
their C twin.
"""

from __future__ import annotations

import math
from collections.abc import Callable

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
    number (a box with a NaN bound is never decided; see the module docstring)."""
    return np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)


def _undefined(where: NDArray[np.bool_], lo: Array, hi: Array) -> tuple[Array, Array]:
    """NaN bounds (unknown) where the operation may give NaN on its operands' intervals:
    the rule of the module docstring, the same for every operation."""
    return _unknown(where, lo, hi)


def _holds(v: float, a: Array, b: Array) -> NDArray[np.bool_]:
    """Where [a, b] holds the value ``v`` (a bound of +-inf holds inf)."""
    return (a <= v) & (b >= v)


def _infinite(a: Array, b: Array) -> NDArray[np.bool_]:
    """Where [a, b] may hold an infinite value."""
    return np.isinf(a) | np.isinf(b)


def _mul(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    """Undefined where one factor may be 0 and the other infinite (0 * inf is NaN)."""
    nan = (_holds(0.0, a, b) & _infinite(c, d)) | (_holds(0.0, c, d) & _infinite(a, b))
    with np.errstate(invalid="ignore", over="ignore"):
        p = np.stack([a * c, a * d, b * c, b * d])
        lo, hi = _down(p.min(axis=0)), _up(p.max(axis=0))
    return _undefined(nan | _nan_in(a, b, c, d), lo, hi)


def _div(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    """Through 0, x / 0 is +-inf ([-inf, inf]) where x is surely nonzero and undefined
    where x may be 0 (0 / 0); inf / inf is undefined too."""
    through_zero = _holds(0.0, c, d)
    nan = (through_zero & _holds(0.0, a, b)) | (_infinite(a, b) & _infinite(c, d))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        q = np.stack([a / c, a / d, b / c, b / d])
        lo, hi = _down(q.min(axis=0)), _up(q.max(axis=0))
    lo, hi = np.where(through_zero, -_INF, lo), np.where(through_zero, _INF, hi)
    return _undefined(nan | _nan_in(a, b, c, d), lo, hi)


def _add(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    """A sum of nonnegatives stays >= 0 (a square's norm under sqrt); undefined where one
    term may be inf and the other -inf."""
    nan = (np.isposinf(b) & np.isneginf(c)) | (np.isneginf(a) & np.isposinf(d))
    with np.errstate(invalid="ignore"):
        lo, hi = _down(a + c), _up(b + d)
    lo = np.where((a >= 0) & (c >= 0), np.maximum(lo, 0.0), lo)
    return _undefined(nan | _nan_in(a, b, c, d), lo, hi)


def _sub(a: Array, b: Array, c: Array, d: Array) -> tuple[Array, Array]:
    """Undefined where both may be inf, or both -inf (inf - inf is NaN)."""
    nan = (np.isposinf(b) & np.isposinf(d)) | (np.isneginf(a) & np.isneginf(c))
    with np.errstate(invalid="ignore"):
        lo, hi = _down(a - d), _up(b - c)
    return _undefined(nan | _nan_in(a, b, c, d), lo, hi)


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
    return _undefined(_infinite(a, b) | _nan_in(a, b), lo, hi)  # sin(inf) is NaN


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
        lo, hi = _undefined(_OUTSIDE[name](a, b), lo, hi)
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
    a pole may lie inside (found with a margin, as :func:`_trig` finds extrema); undefined
    where x may be infinite."""
    k_lo, k_hi = _multiples(a, b, np.pi / 2)
    far = np.maximum(np.abs(a), np.abs(b)) > TRIG_EXACT_BELOW
    with np.errstate(invalid="ignore"):
        lo = _down(np.tan(a), TRANSCENDENTAL_ULPS)
        hi = _up(np.tan(b), TRANSCENDENTAL_ULPS)
    pole = (k_hi >= k_lo) | far
    lo, hi = np.where(pole, -_INF, lo), np.where(pole, _INF, hi)
    return _undefined(_infinite(a, b) | _nan_in(a, b), lo, hi)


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
    lo, hi = _undefined((y_lo == 0) | np.isinf(x_hi), lo, hi)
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
    lo, hi = _undefined(a <= 0, lo, hi)
    return _unknown(_nan_in(a, b, c, d), lo, hi)
