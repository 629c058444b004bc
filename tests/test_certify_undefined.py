"""A value that may be NaN is never a number to certify: the rule of
``verify.interval_ops`` (an operation that may give NaN on its operands' intervals gives
NaN bounds, passed on by every operation), checked where the filter's own arithmetic turns
NaN into numbers (fmin(NaN, 1) is 1, a comparison with NaN is false) and so a finite range
built from it would prove a false claim.

Two parts: a fuzz of random expression trees that mix out-of-domain operations with every
bounded one, against the function's own double-precision values at points of each box
(the filter's semantics: where one is NaN, the bounds must be unknown; elsewhere they must
hold it, infinities included), in NumPy and in C; and the false proofs that the old rule
([-inf, inf], then a bounded operation) let through, on every path that decides a claim
(certify, certify_jointly, certify_filter; C and NumPy; a state index and the paper's
per-obstacle claim)."""

import shutil

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safefilter import SSA, ControlAffineSystem, SafetyIndex, StateIndex
from verify import certify, certify_filter, certify_jointly
from verify.interval import IntervalFunction

X = ca.SX.sym("x", 2)
UNDEFINED_SOMEWHERE = {  # each NaN on part of the real line (or of the plane)
    "sqrt": ca.sqrt,
    "log": ca.log,
    "asin": ca.asin,
    "acos": ca.acos,
    "acosh": ca.acosh,
    "atanh": ca.atanh,
    "log1p": ca.log1p,
    "pow1.5": lambda a: a**1.5,
    "inv": lambda a: 1 / a,
    "tan": ca.tan,
    "exp": ca.exp,  # inf, and then inf - inf
}
BOUNDED = {  # each makes a finite range of [-inf, inf], or of anything
    "tanh": ca.tanh,
    "sin": ca.sin,
    "cos": ca.cos,
    "atan": ca.atan,
    "erf": ca.erf,
    "sign": ca.sign,
    "floor": lambda a: ca.floor(ca.tanh(a)),
    "ceil": lambda a: ca.ceil(ca.atan(a)),
    "fmin": lambda a: ca.fmin(a, 1.0),
    "fmax": lambda a: ca.fmax(a, -1.0),
    "lt": lambda a: a < 0.5,
    "le": lambda a: a <= 0.5,
    "if_else": lambda a: ca.if_else(a < 0.5, 1.0, 2.0),
    "zero": lambda a: X[1] * a,  # with x1's side 0 wide at 0
    "fabs": lambda a: ca.fmin(ca.fabs(a), 2.0),
}
BINARY = {
    "add": lambda a, b: a + b,
    "sub": lambda a, b: a - b,
    "mul": lambda a, b: a * b,
    "div": lambda a, b: a / b,
    "fmod": ca.fmod,
    "pow": ca.power,
    "atan2": ca.atan2,
    "hypot": ca.hypot,
}


def trees(depth: int):
    leaf = st.one_of(
        st.just(("x",)),
        st.tuples(st.just("c"), st.sampled_from([0.0, 0.5, -2.0, 1e3, 800.0])),
    )
    if depth == 0:
        return leaf
    sub = trees(depth - 1)
    return st.one_of(
        leaf,
        st.tuples(st.just("u"), st.sampled_from(sorted(UNDEFINED_SOMEWHERE)), sub),
        st.tuples(st.just("b"), st.sampled_from(sorted(BOUNDED)), sub),
        st.tuples(st.just("2"), st.sampled_from(sorted(BINARY)), sub, sub),
    )


def build(tree) -> ca.SX:
    kind = tree[0]
    if kind == "x":
        return X[0]
    if kind == "c":
        return ca.SX(tree[1])
    if kind == "u":
        return UNDEFINED_SOMEWHERE[tree[1]](build(tree[2]))
    if kind == "b":
        return BOUNDED[tree[1]](build(tree[2]))
    return BINARY[tree[1]](build(tree[2]), build(tree[3]))


def check(evaluator, tree, centre: float, width: float, x1: float) -> None:
    """At points of the box (x0 in [centre -+ width / 2], x1 a point), the function's
    double value: NaN somewhere means unknown bounds; elsewhere it lies in them."""
    fn = ca.Function("f", [X], [build(tree)])
    lo = np.array([centre - 0.5 * width, x1])
    hi = np.array([centre + 0.5 * width, x1])
    with np.errstate(all="ignore"):
        olo, ohi = evaluator(fn)(lo[None, :], hi[None, :])
    low, high = float(olo[0, 0]), float(ohi[0, 0])
    points = np.concatenate([[lo[0], hi[0], centre], np.linspace(lo[0], hi[0], 23)])
    values = [float(fn(np.array([p, x1]))) for p in points]
    if np.isnan(low) or np.isnan(high):
        assert np.isnan(low) and np.isnan(high), (tree, low, high)
        return
    for p, v in zip(points, values, strict=True):
        assert not np.isnan(v), f"{tree}: NaN at x0={p} inside the finite bounds [{low}, {high}]"
        assert low <= v <= high, (tree, p, low, high, v)


boxes = st.tuples(
    st.sampled_from([-3.0, -1.0, -0.5, 0.0, 0.25, 1.0, 2.0, 700.0]),
    st.sampled_from([0.0, 1e-3, 0.5, 2.0, 10.0]),
    st.sampled_from([0.0, 1.0]),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=trees(3), box=boxes)
def test_nan_is_never_hidden_numpy(tree, box):
    check(IntervalFunction, tree, *box)


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tree=trees(3), box=boxes)
def test_nan_is_never_hidden_in_c(tree, box):
    from verify.interval_c import CompiledIntervalFunction

    check(CompiledIntervalFunction, tree, *box)


def test_the_zero_factor_and_inf_minus_inf_are_unknown():
    """0 * [-inf, inf] was taken as 0, and inf - inf as [-inf, inf]: the filter gets NaN,
    which fmin turns into 1."""
    from verify.interval_c import CompiledIntervalFunction

    x = ca.SX.sym("x", 2)
    cases = [  # (expression, box lo, box hi): x1's side is the point 0
        (x[1] * ca.sqrt(x[0]), [-1.0, 0.0], [-0.5, 0.0]),
        (x[1] * (1 / x[0]), [0.0, 0.0], [1.0, 0.0]),
        (ca.exp(x[0]) - ca.exp(x[0] + 1), [900.0, 0.0], [901.0, 0.0]),
    ]
    for expr, lo, hi in cases:
        fn = ca.Function("f", [x], [ca.fmin(expr, 1.0)])
        assert float(fn(np.array(lo))) == 1.0  # the filter: fmin(NaN, 1) at the box's corner
        for ev in (IntervalFunction, CompiledIntervalFunction):
            with np.errstate(all="ignore"):
                olo, ohi = ev(fn)(np.array([lo]), np.array([hi]))
            assert np.isnan(olo[0, 0]) and np.isnan(ohi[0, 0]), (expr, ev, olo, ohi)


# ---- the false proofs, on every path that decides a claim ----------------------------

_x, _u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
_SYSTEM = ControlAffineSystem.from_dynamics(_x, _u, x_dot=ca.vertcat(_u, 0, 0), u_min=-1, u_max=1)
_HIDDEN = {  # each NaN for the filter on x1 < 0, where fmin turns it into 1: phi = 1 + ...
    "tanh": ca.tanh(ca.sqrt(_x[1])) - 1.5,
    "sin": ca.sin(ca.sqrt(_x[1])) - 1.5,
    "atan": ca.atan(ca.sqrt(_x[1])) - 2.0,
    "erf": ca.erf(ca.log(_x[1])) - 1.5,
    "sign": ca.sign(ca.asin(_x[1] - 5)) - 1.5,
    "floor": ca.floor(ca.tanh(_x[1] ** 0.5)) - 1.5,
    "zero": _x[2] * ca.sqrt(_x[1]) - 1.5,  # x2's side is [0, 0]
    "inf-inf": ca.tanh(ca.exp(-1000 * _x[1]) - ca.exp(-1000 * _x[1] + 1)) - 1.5,
}
_BOX = ([-1.0, -1.0, 0.0], [1.0, -0.5, 0.0])


@pytest.mark.parametrize("name", sorted(_HIDDEN))
@pytest.mark.parametrize("compiled", [False, True])
def test_a_hidden_nan_is_refuted_on_every_path(name, compiled):
    """The issue's example and its kin: phi = fmin(<NaN>, 1) + 1e-3 x0 is 1 for the filter
    on the whole box, and no control keeps phi_dot <= -phi there."""
    index = StateIndex(_SYSTEM, [ca.fmin(_HIDDEN[name], 1.0) + 1e-3 * _x[0]])
    assert float(ca.Function("p", [_x], [index.phi[0]])([0.0, -0.75, 0.0])) == 1.0
    opts = {"compiled": compiled, "max_boxes": 5_000}
    assert certify(index, _BOX, None, eta=1.0, **opts).status == "refuted"
    assert certify_jointly(SSA(index, 1.0), _BOX, None, **opts).status == "refuted"
    assert certify_filter(SSA(index, 1.0), _BOX, None, **opts).status == "refuted"


@pytest.mark.parametrize("compiled", [False, True])
def test_a_hidden_nan_term_does_not_prove_the_papers_refuted_claim(compiled):
    """A term that is 0 for the filter (floor(fmin(NaN, 0) + 0.5), whose derivative is 0)
    but was [-3, -1] for certify made the paper's refuted k = 1 claim "proved" in one box."""
    from verify.__main__ import _parser, build_claim

    args = _parser().parse_args(["certify"])
    system, obs, paper, x_box, o_box, where = build_claim(args)
    o = obs.state
    term = ca.floor(ca.fmin(ca.tanh(ca.sqrt(-1 - o[0] ** 2)) - 2.0, 0.0) + 0.5)
    hidden = SafetyIndex(system, obs, paper.phi + 10 * term)
    filt_phi = ca.Function("p", [system.state, o], [hidden.phi - paper.phi])
    assert float(filt_phi(np.zeros(4), np.array([0.1, 0, 0, 0]))) == 0.0  # the filter: 0
    cert = certify(
        hidden, x_box, o_box, args.eta, where=where, max_boxes=100_000, compiled=compiled
    )
    assert cert.status == "refuted"
