"""The faster certificate: C evaluation, the centred form, the smear split, best-first
search. Each is checked against the plain way, never by the clock."""

import shutil

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safefilter import ControlAffineSystem, ObstacleModel, SafetyIndex
from verify.bounds import NumpyStep, centred_form_applies, gradient_function
from verify.certify import certify, margin_function
from verify.frontier import Frontier, buckets
from verify.interval import IntervalFunction

needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")


def relative(d_min=0.12, k=1.0, d_low=0.03, d_high=0.12, v=0.04):
    """The CLI's claim without a velocity bound, in relative coordinates."""
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=None)
    obstacle = ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(system, obstacle, d_min=d_min, k=k)
    x, o = system.state, obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    boxes = ([0, 0, -v, -v], [0, 0, v, v]), ([-d_high, -d_high, 0, 0], [d_high, d_high, 0, 0])
    return index, [d - d_low, d_high - d], boxes


@needs_cc
def test_compiled_bounds_equal_numpy_bounds_bit_for_bit():
    from verify.interval_c import CompiledIntervalFunction

    index, where, _ = relative()
    fn = margin_function(index, 0.5, where)
    grad = gradient_function(index, fn)
    rng = np.random.default_rng(1)
    centre = rng.uniform(-0.15, 0.15, (5000, 8))
    half = rng.uniform(0, 0.05, (5000, 8)) * (rng.uniform(size=(5000, 8)) < 0.8)
    lo, hi = centre - half, centre + half
    for f in (fn, grad):
        with np.errstate(all="ignore"):
            a, b = IntervalFunction(f)(lo, hi), CompiledIntervalFunction(f)(lo, hi)
        assert np.array_equal(a[0], b[0], equal_nan=True)
        assert np.array_equal(a[1], b[1], equal_nan=True)
    got = CompiledIntervalFunction(fn).point(centre)
    want = np.asarray(fn.map(len(centre))(centre[:, :4].T, centre[:, 4:].T)).T
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-300)


@needs_cc
@pytest.mark.parametrize("tighten", [True, False, "phi"])
def test_compiled_step_makes_the_same_boxes_as_numpy(tighten):
    from verify.interval_c import CompiledIntervalFunction

    index, where, _ = relative()
    fn = margin_function(index, 0.5, where)
    grad = gradient_function(index, fn, kinks=tighten is True) if tighten else None
    phi_only = tighten == "phi"
    rng = np.random.default_rng(2)
    centre = np.c_[np.zeros((4000, 2)), rng.uniform(-0.04, 0.04, (4000, 2)),
                   rng.uniform(-0.12, 0.12, (4000, 2)), np.zeros((4000, 2))]  # fmt: skip
    half = rng.uniform(0, 0.01, (4000, 8)) * np.r_[0, 0, 1, 1, 1, 1, 0, 0]
    lo, hi = centre - half, centre + half
    scale = np.r_[1, 1, 0.08, 0.08, 0.24, 0.24, 1, 1]
    free = scale != 1
    with np.errstate(all="ignore"):
        va, a = NumpyStep(fn, grad).step(lo, hi, scale, free, phi_only)
        vb, b = CompiledIntervalFunction(fn, grad).step(lo, hi, scale, free, phi_only)
    assert 0 < len(a["index"]) < len(lo)  # some decided, some not
    assert set(a) == set(b)
    for key in a:
        if key == "values":
            np.testing.assert_allclose(a[key], b[key], rtol=1e-13, atol=1e-300)
        else:
            assert np.array_equal(a[key], b[key], equal_nan=True), key
    assert va == pytest.approx(vb, rel=1e-12)


@needs_cc
def test_compiled_and_numpy_certify_agree_on_every_verdict():
    index, where, (bx, bo) = relative()
    for kwargs in ({}, {"max_boxes": 20_000}):
        a = certify(index, bx, bo, 0.5, where=where, compiled=True, **kwargs)
        b = certify(index, bx, bo, 0.5, where=where, compiled=False, **kwargs)
        assert (a.status, a.boxes) == (b.status, b.boxes)
    bad, where_bad, (bx, bo) = relative(k=0.05)
    a = certify(bad, bx, bo, 0.5, where=where_bad, compiled=True)
    b = certify(bad, bx, bo, 0.5, where=where_bad, compiled=False)
    assert a.status == b.status == "refuted"
    np.testing.assert_array_equal(a.counterexample[1], b.counterexample[1])


def test_centred_form_and_smear_split_need_fewer_boxes_for_the_same_proof():
    index, where, (bx, bo) = relative()
    plain = certify(
        index, bx, bo, 0.5, where=where, tighten=False, search="depth", max_boxes=4_000_000
    )
    fast = certify(index, bx, bo, 0.5, where=where)
    assert plain.status == fast.status == "proved"
    assert fast.boxes * 10 < plain.boxes  # 95,103 vs 3,131,751 boxes when written


@pytest.mark.slow
def test_d_low_001_is_proved_where_the_natural_form_stays_unknown():
    index, where, (bx, bo) = relative(d_low=0.01, d_high=0.18)
    assert certify(index, bx, bo, 0.5, where=where, max_boxes=3_000_000).status == "proved"
    plain = certify(index, bx, bo, 0.5, where=where, tighten=False, max_boxes=1_500_000)
    assert plain.status == "unknown"


def test_the_centred_form_is_not_used_across_jumps():
    x = ca.SX.sym("x", 2)
    assert centred_form_applies(ca.Function("f", [x], [ca.sqrt(x[0] ** 2 + x[1]) / x[0]]))
    for jump in (ca.sign(x[0]), ca.if_else(x[0] < 0, 1, x[1]), x[0] ** 1.5, ca.floor(x[1])):
        assert not centred_form_applies(ca.Function("f", [x], [jump + x[1]]))


def test_a_jumping_index_is_certified_with_the_natural_form_only():
    """phi with a step in it: no gradient function, and certify still decides soundly."""
    system = ControlAffineSystem.double_integrator(1, u_max=3.0, v_max=None)
    obstacle = ObstacleModel.constant_velocity(1)
    p, v = system.state[0] - obstacle.state[0], system.state[1] - obstacle.state[1]
    jump = 0.005 * ca.sign(p - 0.5)  # a step of 0.01 at p = 0.5
    index = SafetyIndex(system, obstacle, 0.1 - p - v + jump)
    assert gradient_function(index, margin_function(index, 0.5)) is None
    cert = certify(index, ([0, -1], [0, 1]), ([-1, 0], [1, 0]), 0.5, max_boxes=200_000)
    assert cert.status == "proved"


@pytest.mark.parametrize("tighten", ["phi", True])
def test_unknown_best_first_leaves_deeper_boxes_than_depth_first(tighten):
    index, where, (bx, bo) = relative()
    kw = {"where": where, "max_boxes": 30_000, "batch": 512, "tighten": tighten}
    best = certify(index, bx, bo, 0.5, **kw)
    depth = certify(index, bx, bo, 0.5, search="depth", **kw)
    assert best.status == depth.status == "unknown"

    def largest(cert):  # the largest undecided box's share of the region
        return max(np.prod((hi - lo)[2:6] / np.r_[0.08, 0.08, 0.24, 0.24])
                   for lo, hi in cert.undecided)  # fmt: skip

    assert largest(best) * 16 <= largest(depth)  # 2^-15 and 2^-10 when written
    # with the split as the search order was measured on: 0.90 and 0.70 decided
    if tighten == "phi":
        assert best.proved_fraction > depth.proved_fraction + 0.1
    else:  # the split that follows the margin too helps depth-first most: 0.93 and 0.86
        assert best.proved_fraction > depth.proved_fraction + 0.05


def test_best_first_still_refutes_a_thin_violation_quickly():
    """The paper's strict boundary claim fails only inside the band 0 <= phi <= 1e-3."""
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02)
    obstacle = ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)
    x, o = system.state, obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    where = [d - 0.03, 0.18 - d, 1e-3 - index.phi]
    cert = certify(
        index, ([0, 0, -0.02, -0.02], [0, 0, 0.02, 0.02]),
        ([-0.18, -0.18, -0.02, -0.02], [0.18, 0.18, 0.02, 0.02]), 0.5,
        where=where, max_boxes=2_000_000,
    )  # fmt: skip
    assert cert.status == "refuted"


def test_frontier_pops_best_first_and_half_from_the_dive():
    f = Frontier(1, max_open=100)
    f.push(np.zeros((3, 1)), np.ones((3, 1)), np.array([1e-3, 5.0, 0.2]))
    f.push_dive(np.full((4, 1), 7.0), np.full((4, 1), 8.0))
    lo, _, dived = f.pop(4)
    assert dived.tolist() == [True, True, False, False]
    assert lo[:2, 0].tolist() == [7.0, 7.0] and len(f) == 3
    f2 = Frontier(1)
    f2.push(np.arange(3.0)[:, None], np.arange(3.0)[:, None] + 1, np.array([1e-3, 5.0, 0.2]))
    lo, _, dived = f2.pop(3)
    assert lo[:, 0].tolist() == [1.0, 2.0, 0.0]  # priority 5, then 0.2, then 1e-3
    assert dived.tolist() == [True, False, False]  # an empty dive restarts from the best
    assert buckets(np.array([np.inf, np.nan, -1.0, 0.0]))[:2].tolist() == [2048, 2048]


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pushes=st.lists(st.integers(1, 50), min_size=1, max_size=30), n=st.integers(1, 64))
def test_frontier_loses_and_duplicates_no_box(pushes, n):
    f = Frontier(1, max_open=40)
    rng = np.random.default_rng(len(pushes))
    seen, label = [], 0.0
    for k in pushes:
        rows = np.arange(label, label + k)[:, None]
        label += k
        if rng.uniform() < 0.5:
            f.push(rows, rows, rng.exponential(size=k))
        else:
            f.push_dive(rows, rows)
        lo, _, _ = f.pop(n)
        seen += lo[:, 0].tolist()
    seen += [float(lo[0]) for lo, _ in f.boxes()]
    assert sorted(seen) == list(np.arange(label))


def test_search_option_is_checked():
    index, where, (bx, bo) = relative()
    with pytest.raises(ValueError, match="search must be"):
        certify(index, bx, bo, 0.5, where=where, search="breadth")


@needs_cc
def test_compiled_intervals_equal_numpy_on_infinite_and_nan_bounds():
    """Every operation, on bounds drawn from -inf, -1, 0, 1, inf and NaN: the same bits
    (NaN where NumPy gives NaN: an unknown bound must stay unknown, never become a number)."""
    from verify.interval_c import CompiledIntervalFunction

    x = ca.SX.sym("x", 2)
    a, b = x[0], x[1]
    outs = [-a, 2 * a, a**2, ca.sqrt(a), ca.fabs(a), ca.sign(a), ca.exp(a), ca.log(a),
            ca.sin(a), ca.cos(a), 1 / a, a**3, a**1.5, a**-2, a + b, a - b, a * b, a / b,
            ca.fmin(a, b), ca.fmax(a, b), a < b, a <= b, ca.if_else(a < 0.5, b, 0),
            ca.tanh(a), ca.atan(a), ca.asin(a), ca.acos(a), ca.tan(a), ca.atan2(a, b),
            ca.logic_not(a), ca.logic_and(a, b), ca.logic_or(a, b), a == b, a != b,
            ca.if_else(a < 0.5, b, 2 * a), ca.sinh(a), ca.cosh(a), ca.log1p(a),
            ca.hypot(a, b)]  # fmt: skip
    # expm1 is left out: NumPy's expm1(1) and the C library's differ by an ulp (both lie
    # inside the widening: tests/test_certify_operations.py checks each one's enclosure)
    fn = ca.Function("every_op", [x], [ca.vertcat(*outs)])
    special = [-np.inf, -1.0, 0.0, 1.0, np.inf, np.nan]
    pairs = [(lo, hi) for lo in special for hi in special]
    lo = np.array([[p[0], q[0]] for p in pairs for q in pairs])
    hi = np.array([[p[1], q[1]] for p in pairs for q in pairs])
    with np.errstate(all="ignore"):
        want = IntervalFunction(fn)(lo, hi)
    got = CompiledIntervalFunction(fn)(lo, hi)
    for w, g in zip(want, got, strict=True):
        bad = ~((w == g) | (np.isnan(w) & np.isnan(g)))
        assert not bad.any(), (np.argwhere(bad)[:5], lo[bad.any(axis=1)][:3])
