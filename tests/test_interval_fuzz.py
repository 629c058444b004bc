"""Interval arithmetic is sound on random expression trees over the supported operations.

Each tree is built twice: as a CasADi SX expression (evaluated over boxes by
``IntervalFunction`` and by its C twin) and as an mpmath expression evaluated at 60 digits
(more where fmod and remainder need it) at points of the box, endpoints included (constant
subtrees, which CasADi folds in double precision as it builds them, are taken as folded).
Every defined exact value must lie in the computed interval. Boxes include ones through
zero and magnitudes from 1e-6 to 1e15. Built of correctly rounded operations only, the
NumPy and the C bounds are the same bits; NumPy's own transcendental functions differ from
the C library's by an ulp here and there (both within the widening).
"""

import shutil

import casadi as ca
import mpmath
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from verify.interval import IntervalFunction

mpmath.mp.dps = 60
X = ca.SX.sym("x", 2)

UNARY = {
    "neg": (lambda a: -a, lambda a: -a),
    "sq": (lambda a: a**2, lambda a: a * a),
    "sqrt": (ca.sqrt, mpmath.sqrt),
    "sin": (ca.sin, mpmath.sin),
    "cos": (ca.cos, mpmath.cos),
    "exp": (ca.exp, mpmath.exp),
    "log": (ca.log, mpmath.log),
    "fabs": (ca.fabs, abs),
    "sign": (ca.sign, lambda a: mpmath.sign(a)),
    "inv": (lambda a: 1 / a, lambda a: 1 / a),
    "cube": (lambda a: a**3, lambda a: a**3),
    "pow1.5": (lambda a: a**1.5, lambda a: mpmath.power(a, mpmath.mpf(1.5))),
    "pow-2": (lambda a: a**-2, lambda a: mpmath.power(a, -2)),
    "pow-0.5": (lambda a: a**-0.5, lambda a: mpmath.power(a, mpmath.mpf(-0.5))),
    "tanh": (ca.tanh, mpmath.tanh),
    "atan": (ca.atan, mpmath.atan),
    "asin": (ca.asin, mpmath.asin),
    "acos": (ca.acos, mpmath.acos),
    "tan": (ca.tan, mpmath.tan),
    "sinh": (ca.sinh, mpmath.sinh),
    "cosh": (ca.cosh, mpmath.cosh),
    "expm1": (ca.expm1, mpmath.expm1),
    "log1p": (ca.log1p, mpmath.log1p),
    "asinh": (ca.asinh, mpmath.asinh),
    "acosh": (ca.acosh, mpmath.acosh),
    "atanh": (ca.atanh, mpmath.atanh),
    "erf": (ca.erf, mpmath.erf),
    "floor": (ca.floor, mpmath.floor),
    "ceil": (ca.ceil, mpmath.ceil),
}
BINARY = {
    "add": (lambda a, b: a + b, lambda a, b: a + b),
    "sub": (lambda a, b: a - b, lambda a, b: a - b),
    "mul": (lambda a, b: a * b, lambda a, b: a * b),
    "div": (lambda a, b: a / b, lambda a, b: a / b),
    "fmin": (ca.fmin, min),
    "fmax": (ca.fmax, max),
    "lt": (lambda a, b: a < b, lambda a, b: mpmath.mpf(a < b)),
    "le": (lambda a, b: a <= b, lambda a, b: mpmath.mpf(a <= b)),
    "fmod": (ca.fmod, lambda a, b: c_fmod(a, b, nearest=False)),
    "remainder": (ca.remainder, lambda a, b: c_fmod(a, b, nearest=True)),
    "pow": (ca.power, mpmath.power),
    "atan2": (ca.atan2, mpmath.atan2),
    "hypot": (ca.hypot, mpmath.hypot),
    "copysign": (ca.copysign, lambda a, b: abs(a) * mpmath.sign(b)),
}
CORRECTLY_ROUNDED = {"neg", "sq", "sqrt", "fabs", "sign", "inv", "floor", "ceil", "add",
                     "sub", "mul", "div", "fmin", "fmax", "lt", "le", "fmod", "remainder",
                     "copysign"}  # fmt: skip


def c_fmod(a, b, nearest):
    """C's fmod (x's sign; mpmath's fmod takes y's) or remainder (the nearest quotient,
    ties to even), exactly: with enough bits for the quotient, n * b is exact."""
    bits = int(mpmath.log(abs(a) / abs(b) + 2, 2)) + 3 * mpmath.mp.prec if a else 0
    with mpmath.workprec(max(bits, mpmath.mp.prec)):
        q = a / b
        n = mpmath.nint(q) if nearest else (mpmath.floor(q) if q >= 0 else mpmath.ceil(q))
        r = a - n * b
        if not nearest and r != 0 and (r < 0) != (a < 0):  # q rounded onto an integer
            r += b if (r < 0) == (b > 0) else -b
        return +r


class Undefined(Exception):
    pass


def trees(depth: int, only=None):
    """Random trees of the operations in ``only`` (every one by default)."""
    leaf = st.one_of(
        st.sampled_from([("x", 0), ("x", 1)]),
        st.tuples(st.just("c"), st.sampled_from([0.5, -2.0, 3.0, 1e-3, 7.5e4])),
    )
    if depth == 0:
        return leaf
    sub = trees(depth - 1, only)
    return st.one_of(
        leaf,
        st.tuples(st.sampled_from(sorted(k for k in UNARY if only is None or k in only)), sub),
        st.tuples(
            st.sampled_from(sorted(k for k in BINARY if only is None or k in only)), sub, sub
        ),
    )


def build(tree):
    kind = tree[0]
    if kind == "x":
        return X[tree[1]]
    if kind == "c":
        return ca.SX(tree[1])
    if kind in UNARY:
        return UNARY[kind][0](build(tree[1]))
    return BINARY[kind][0](build(tree[1]), build(tree[2]))


def exact(tree, point):
    kind = tree[0]
    if kind not in ("x", "c") and build(tree).is_constant():
        # CasADi folds constant subexpressions in double precision when it builds them;
        # the function is that constant (as the filter computes it), so compare to it
        value = float(ca.evalf(build(tree)))
        if not np.isfinite(value):
            raise Undefined
        return mpmath.mpf(value)
    if kind == "x":
        return mpmath.mpf(float(point[tree[1]]))
    if kind == "c":
        return mpmath.mpf(tree[1])
    if kind in UNARY:
        a = exact(tree[1], point)
        if kind in ("sqrt", "pow1.5") and a < 0 or kind in ("log", "pow-0.5") and a <= 0:
            raise Undefined
        if kind in ("inv", "pow-2") and a == 0:
            raise Undefined
        if kind == "acosh" and a < 1 or kind == "atanh" and abs(a) >= 1:
            raise Undefined
        if kind in ("asin", "acos") and abs(a) > 1 or kind == "log1p" and a <= -1:
            raise Undefined
        if kind in ("sinh", "cosh", "expm1") and abs(a) > 700:
            raise Undefined  # beyond double range: the interval says inf
        if kind == "exp" and a > 700:
            raise Undefined  # beyond double range: the interval says inf
        return UNARY[kind][1](a)
    a, b = exact(tree[1], point), exact(tree[2], point)
    if kind in ("div", "fmod", "remainder") and b == 0 or kind == "pow" and a <= 0:
        raise Undefined
    if kind == "copysign" and b == 0 or kind == "atan2" and b <= 0 and a == 0:
        raise Undefined  # the sign of a zero, which mpmath does not keep
    if kind == "pow" and b * mpmath.log(a) > 700:
        raise Undefined  # beyond double range: the interval says inf
    return BINARY[kind][1](a, b)


magnitude = st.sampled_from([1e-6, 1e-3, 1.0, 10.0, 1e3, 1e8, 1e15])
boxes = st.tuples(
    st.tuples(st.floats(-1, 1), st.floats(0, 1), magnitude),
    st.tuples(st.floats(-1, 1), st.floats(0, 1), magnitude),
)


def box_of(box):
    lo = np.array([c * m - 0.5 * w * m for c, w, m in box])
    hi = np.array([c * m + 0.5 * w * m for c, w, m in box])
    return lo, hi


def check_enclosed(evaluator, tree, box):
    """Every defined exact value of ``tree`` at points of ``box`` lies in its bounds."""
    lo, hi = box_of(box)
    with np.errstate(all="ignore"):
        olo, ohi = evaluator(ca.Function("f", [X], [build(tree)]))(lo[None, :], hi[None, :])
    low, high = float(olo[0, 0]), float(ohi[0, 0])
    if np.isnan(low) or np.isnan(high):  # "unknown" (an inf - inf inside): sound, both NaN
        assert np.isnan(low) and np.isnan(high), (tree, low, high)
        return
    rng = np.random.default_rng(0)
    points = [lo, hi, np.array([lo[0], hi[1]]), np.array([hi[0], lo[1]]), 0.5 * (lo + hi)]
    points += list(rng.uniform(lo, hi, (20, 2)))
    if lo[0] <= 0 <= hi[0]:
        points.append(np.array([0.0, 0.5 * (lo[1] + hi[1])]))
    for p in points:
        try:
            v = exact(tree, p)
        except (Undefined, ZeroDivisionError, ValueError):
            continue
        if not mpmath.isfinite(v) or isinstance(v, mpmath.mpc):
            continue
        assert mpmath.mpf(low) <= v <= mpmath.mpf(high), (tree, p.tolist(), low, high, v)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=trees(3), box=boxes)
def test_random_trees_are_enclosed(tree, box):
    check_enclosed(IntervalFunction, tree, box)


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=trees(3), box=boxes)
def test_random_trees_are_enclosed_in_c(tree, box):
    from verify.interval_c import CompiledIntervalFunction

    check_enclosed(CompiledIntervalFunction, tree, box)


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=trees(3, only=CORRECTLY_ROUNDED), box=boxes)
def test_compiled_intervals_equal_numpy_intervals(tree, box):
    """Of correctly rounded operations, the C evaluator computes the same results with
    the same widening as NumPy: the same bits."""
    from verify.interval_c import CompiledIntervalFunction

    lo, hi = (b[None, :] for b in box_of(box))
    fn = ca.Function("f", [X], [build(tree)])
    with np.errstate(all="ignore"):
        want = IntervalFunction(fn)(lo, hi)
    got = CompiledIntervalFunction(fn)(lo, hi)
    assert np.array_equal(want[0], got[0], equal_nan=True), (tree, want, got)
    assert np.array_equal(want[1], got[1], equal_nan=True), (tree, want, got)
