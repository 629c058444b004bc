"""Interval arithmetic is sound on random expression trees over every supported operation.

Each tree is built twice: as a CasADi SX expression (evaluated over boxes by
``IntervalFunction``) and as an mpmath expression evaluated at 60 digits at points of the
box, endpoints included (constant subtrees, which CasADi folds in double precision as it
builds them, are taken as folded). Every defined exact value must lie in the computed interval.
Boxes include ones through zero and magnitudes from 1e-6 to 1e15.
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
}


class Undefined(Exception):
    pass


def trees(depth: int):
    leaf = st.one_of(
        st.sampled_from([("x", 0), ("x", 1)]),
        st.tuples(st.just("c"), st.sampled_from([0.5, -2.0, 3.0, 1e-3, 7.5e4])),
    )
    if depth == 0:
        return leaf
    sub = trees(depth - 1)
    return st.one_of(
        leaf,
        st.tuples(st.sampled_from(sorted(UNARY)), sub),
        st.tuples(st.sampled_from(sorted(BINARY)), sub, sub),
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
        if kind == "exp" and a > 700:
            raise Undefined  # beyond double range: the interval says inf
        return UNARY[kind][1](a)
    a, b = exact(tree[1], point), exact(tree[2], point)
    if kind == "div" and b == 0:
        raise Undefined
    return BINARY[kind][1](a, b)


magnitude = st.sampled_from([1e-6, 1e-3, 1.0, 10.0, 1e3, 1e8, 1e15])
boxes = st.tuples(
    st.tuples(st.floats(-1, 1), st.floats(0, 1), magnitude),
    st.tuples(st.floats(-1, 1), st.floats(0, 1), magnitude),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=trees(3), box=boxes)
def test_random_trees_are_enclosed(tree, box):
    lo = np.array([c * m - 0.5 * w * m for c, w, m in box])
    hi = np.array([c * m + 0.5 * w * m for c, w, m in box])
    ifn = IntervalFunction(ca.Function("f", [X], [build(tree)]))
    with np.errstate(all="ignore"):
        olo, ohi = ifn(lo[None, :], hi[None, :])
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


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=trees(3), box=boxes)
def test_compiled_intervals_equal_numpy_intervals(tree, box):
    """The C evaluator runs the same operations with the same widening: the same bits."""
    from verify.interval_c import CompiledIntervalFunction

    lo = np.array([[c * m - 0.5 * w * m for c, w, m in box]])
    hi = np.array([[c * m + 0.5 * w * m for c, w, m in box]])
    fn = ca.Function("f", [X], [build(tree)])
    with np.errstate(all="ignore"):
        want = IntervalFunction(fn)(lo, hi)
    got = CompiledIntervalFunction(fn)(lo, hi)
    assert np.array_equal(want[0], got[0], equal_nan=True), (tree, want, got)
    assert np.array_equal(want[1], got[1], equal_nan=True), (tree, want, got)
