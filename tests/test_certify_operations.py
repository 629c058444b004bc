"""Every operation the certificate reads, beyond the paper's index: tan, the inverse
trigonometric functions, atan2, the hyperbolic functions and their inverses, erf, expm1,
log1p, hypot, copysign, floor, ceil, fmod, remainder, a variable power, logic and the
two-branch if_else (whose false branch CasADi writes with a logical not). Each encloses its
values in NumPy and in C, and an index built with them is proved or refuted as the
filter's exact LP says."""

import shutil

import casadi as ca
import numpy as np
import pytest
from conftest import lp_violation, sampled_ok

from safefilter import CBF, SSA, ControlAffineSystem, StateIndex
from safefilter.errors import RelativeDegreeError, UndefinedIndexError
from verify import certify
from verify.bounds import centred_form_applies
from verify.falsify import violation
from verify.interval import IntervalFunction

_x = ca.SX.sym("x", 2)
_a, _b = _x[0], _x[1]
OPERATIONS = {
    "tanh": ca.tanh(_a),
    "atan": ca.atan(_a),
    "asin": ca.asin(0.3 * _a),  # defined for |a| <= 3.3: boxes inside, across and outside
    "acos": ca.acos(0.3 * _a),
    "tan": ca.tan(_a),
    "sinh": ca.sinh(_a),
    "cosh": ca.cosh(_a),
    "expm1": ca.expm1(_a),
    "log1p": ca.log1p(_a),
    "asinh": ca.asinh(_a),
    "acosh": ca.acosh(_a + 3),  # defined from a = -2 on
    "atanh": ca.atanh(0.3 * _a),  # infinite at |a| = 3.3
    "erf": ca.erf(_a),
    "floor": ca.floor(_a),
    "ceil": ca.ceil(_a),
    "copysign": ca.copysign(_a, _b),
    "fmod": ca.fmod(_a, _b),
    "remainder": ca.remainder(_a, _b),
    "fmod_constant": ca.fmod(_a, 0.75),
    "remainder_2pi": ca.remainder(3 * _a, 2 * np.pi),
    "power": _a**_b,
    "printme": _a.printme(0),
    "hypot": ca.hypot(_a, _b),
    "atan2": ca.atan2(_a, _b),
    "not": ca.logic_not(_a),
    "and": ca.logic_and(_a, _b),
    "or": ca.logic_or(_a, _b),
    "eq": _a == _b,
    "ne": _a != _b,
    "if_else": ca.if_else(_a < 0.5, _b, 2 * _a),
    "composed": ca.atan2(ca.tanh(_a) - 0.2, ca.acos(ca.sin(_b))) * ca.tan(0.3 * _b),
}


def evaluators():
    """The NumPy evaluator, and the compiled one where a C compiler is there."""
    yield IntervalFunction
    if shutil.which("cc") is not None:
        from verify.interval_c import CompiledIntervalFunction

        yield CompiledIntervalFunction


def boxes(n, seed):
    """Random boxes over [-4, 5], a fifth of their sides of zero width, some with integer
    corners (logic and comparisons on exact values) and some crossing atan2's cut."""
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-4, 3, (n, 2))
    lo[: n // 4] = np.round(lo[: n // 4])
    hi = lo + rng.choice([0.0, 0.01, 0.5, 2.0], (n, 2), p=[0.2, 0.3, 0.3, 0.2])
    return lo, hi, lo + rng.random((n, 2)) * (hi - lo)


@pytest.mark.parametrize("name", sorted(OPERATIONS))
def test_every_operation_encloses_its_values_in_numpy_and_c(name):
    fn = ca.Function(name, [_x], [OPERATIONS[name]])
    lo, hi, point = boxes(20_000, seed=len(name))
    point = np.vstack([point, lo, hi, np.column_stack([lo[:, 0], hi[:, 1]])])
    lo, hi = np.vstack([lo] * 4), np.vstack([hi] * 4)
    value = np.asarray(fn.map(len(point))(point.T)).ravel()
    for evaluator in evaluators():
        with np.errstate(all="ignore"):
            blo, bhi = (b[:, 0] for b in evaluator(fn)(lo, hi))
        inside = (blo <= value) & (value <= bhi)
        unknown = np.isnan(blo) & np.isnan(bhi)  # may be NaN somewhere: never decided
        assert (inside | unknown).all(), (evaluator.__name__, lo[~inside][:3], hi[~inside][:3])
        assert unknown[np.isnan(value)].all(), evaluator.__name__  # NaN is in no range
        finite = np.isfinite(bhi - blo)
        assert finite.mean() > 0.3  # enclosures, not [-inf, inf] everywhere


def test_atan2_across_its_cut_is_the_whole_circle():
    fn = ca.Function("angle", [_x], [ca.atan2(_a, _b)])
    for evaluator in evaluators():
        lo, hi = evaluator(fn)(np.array([[0.0, -2.0]]), np.array([[0.0, -1.0]]))
        assert lo[0, 0] <= -np.pi and hi[0, 0] >= np.pi  # atan2(-0.0, -1) = -pi
        lo, hi = evaluator(fn)(np.array([[0.1, -2.0]]), np.array([[0.2, -1.0]]))
        assert np.pi / 2 < lo[0, 0] < hi[0, 0] < np.pi  # off the cut: the corners
    assert not centred_form_applies(fn)  # its derivative is finite across the cut
    assert centred_form_applies(ca.Function("smooth", [_x], [ca.tanh(_a) + ca.atan(_b)]))


def wedge(theta_max):
    """A single integrator in the plane, |u_i| <= 1, kept below the polar angle theta_max:
    phi = atan2(y, x) - theta_max."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=u, u_min=[-1, -1], u_max=[1, 1])
    return StateIndex(system, [ca.atan2(x[1], x[0]) - theta_max])


def test_an_atan2_index_is_proved_and_refuted_as_the_filters_lp_says():
    box = ([0.5, 0.5], [2.0, 2.0])
    # phi <= 1.03 there and the best control lowers it at (|x| + |y|) / r^2 >= 0.5
    proved = certify(wedge(0.3), box, None, eta=0.1, max_boxes=50_000)
    assert proved.status == "proved" and sampled_ok(wedge(0.3), 0.1, box, n=400)
    refuted = certify(wedge(0.3), box, None, eta=2.0, max_boxes=50_000)
    assert refuted.status == "refuted"
    x, _ = refuted.counterexample
    assert lp_violation(wedge(0.3), 2.0, x) > 0


def kinked():
    """x_dot = u, |u| <= 1, and phi = x - 1 below 0, 2 x - 1 from 0 on (CasADi writes the
    false branch as (!(x < 0)) ? 2 x : 0)."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=u, u_min=[-1], u_max=[1])
    return StateIndex(system, [ca.if_else(x[0] < 0, x[0], 2 * x[0]) - 1])


def test_a_two_branch_if_else_index_is_proved_and_refuted_as_the_filters_lp_says():
    box = ([-1.0], [3.0])  # phi >= 0 from x = 0.5 on, up to phi = 5 at x = 3
    proved = certify(kinked(), box, None, eta=0.3, max_boxes=20_000)  # 0.3 phi <= 2 = |L_g|
    assert proved.status == "proved" and sampled_ok(kinked(), 0.3, box, n=400)
    refuted = certify(kinked(), box, None, eta=0.5, max_boxes=20_000)  # 0.5 * 5 > 2
    assert refuted.status == "refuted"
    x, _ = refuted.counterexample
    assert lp_violation(kinked(), 0.5, x) > 0


def test_a_box_across_an_if_else_condition_is_bounded_by_its_two_branches():
    """CasADi writes if_else(c, a, b) as (c ? a : 0) + ((!c) ? b : 0); added half by half,
    a box across c = 0 would be bounded by 0 as well as by both branches."""
    y = _x[0]
    joined = ca.Function("joined", [_x], [ca.if_else(y < 0, y - 1, y - 2)])
    apart = ca.if_else(y < 0, y - 1, 0) + ca.if_else(ca.logic_not(_b < 0), y - 2, 0)
    two_conditions = ca.Function("apart", [_x], [apart])  # two conditions: no join
    assert IntervalFunction(joined)._joins and not IntervalFunction(two_conditions)._joins
    lo, hi = np.array([[-0.5, -0.5]]), np.array([[0.5, 0.5]])
    for evaluator in evaluators():
        blo, bhi = evaluator(joined)(lo, hi)
        assert blo[0, 0] <= -2.5 and -0.5 <= bhi[0, 0] < -0.49  # the hull of the branches
        blo, bhi = evaluator(two_conditions)(lo, hi)
        assert bhi[0, 0] >= 0.0  # 0 + 0 at y = 0.5, b = -0.5: the halves stay apart


def test_halves_written_by_hand_with_complementary_conditions_are_joined():
    """(y < 0 ? y - 1 : 0) + (0 <= y ? y - 2 : 0) is if_else(y < 0, y - 1, y - 2): across
    y = 0 its bounds are the branches' hull, as for CasADi's own form; so for == and !=."""
    y = _x[0]
    lo, hi = np.array([[-0.5, -0.5]]), np.array([[0.5, 0.5]])
    by_hand = {
        "lt": ca.if_else(y < 0, y - 1, 0) + ca.if_else(y >= 0, y - 2, 0),
        "le": ca.if_else(y > 0, y - 2, 0) + ca.if_else(y <= 0, y - 1, 0),
        "eq": ca.if_else(_b == y, y - 1, 0) + ca.if_else(y != _b, y - 2, 0),
    }
    for name, expr in by_hand.items():
        fn = ca.Function(name, [_x], [expr])
        assert [j[2] is not None for j in IntervalFunction(fn)._joins.values()] == [True]
        for evaluator in evaluators():
            blo, bhi = evaluator(fn)(lo, hi)
            assert blo[0, 0] <= -2.5 and -0.5 <= bhi[0, 0] < -0.49, (name, evaluator.__name__)


def test_halves_by_hand_stay_apart_where_the_comparison_may_see_nan():
    """With sqrt(y) compared, y < 0 makes both comparisons false (NaN) and the sum 0: the
    bounds over a box through y < 0 must not be only the branches' 5 and 6 (they are
    unknown: sqrt may be NaN there)."""
    root = ca.sqrt(_a)
    fn = ca.Function("nan", [_x], [ca.if_else(root < 1, 5, 0) + ca.if_else(1 <= root, 6, 0)])
    assert np.asarray(fn([-0.5, 0.0])).item() == 0.0
    for evaluator in evaluators():
        blo, bhi = evaluator(fn)(np.array([[-1.0, 0.0]]), np.array([[2.0, 0.0]]))
        assert np.isnan(blo[0, 0]) and np.isnan(bhi[0, 0]), evaluator.__name__
        blo, bhi = evaluator(fn)(np.array([[0.25, 0.0]]), np.array([[2.0, 0.0]]))
        assert (blo[0, 0], bhi[0, 0]) == (5.0, 6.0), evaluator.__name__  # numbers: joined


def test_a_piecewise_index_is_proved_across_its_condition_as_its_fmax_form_is():
    """phi = x - 1.8 from x = 1.5 on, else x / 2 - 1.05 (equal at 1.5): as if_else it
    used to stay unknown, every box on x = 1.5 bounded by 0; now it is proved like the
    same function written with fmax."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=u, u_min=[-1, -1], u_max=[1, 1])
    forms = [ca.if_else(x[0] > 1.5, x[0] - 1.8, 0.5 * x[0] - 1.05),
             ca.fmax(x[0] - 1.8, 0.5 * x[0] - 1.05)]  # fmt: skip
    box = ([0.5, 0.5], [2.0, 2.0])
    for phi in forms:
        cert = certify(StateIndex(system, [phi]), box, None, eta=0.5, max_boxes=20_000)
        assert cert.status == "proved", (phi, cert.boxes)
    assert sampled_ok(StateIndex(system, [forms[0]]), 0.5, box, n=400)


def random_expression(rng, x, depth):
    """A random expression over x, built of every operation this file covers."""
    if depth == 0 or rng.random() < 0.25:
        return x[int(rng.integers(len(x.nz)))] if rng.random() < 0.7 else ca.SX(rng.uniform(-2, 2))
    a, b = random_expression(rng, x, depth - 1), random_expression(rng, x, depth - 1)
    unary = [ca.sin, ca.cos, ca.tan, ca.tanh, ca.atan, ca.sinh, ca.cosh, ca.expm1, ca.exp,
             lambda t: ca.asin(ca.tanh(t)), lambda t: ca.acos(0.9 * ca.sin(t)), ca.fabs,
             lambda t: ca.log1p(t**2), lambda t: ca.sqrt(t**2 + 0.1), ca.asinh, ca.erf,
             ca.floor, lambda t: ca.acosh(1 + t**2),
             lambda t: ca.atanh(0.9 * ca.tanh(t))]  # fmt: skip
    binary = [lambda s, t: s + t, lambda s, t: s * t, ca.atan2, ca.hypot, ca.fmin, ca.fmax,
              lambda s, t: ca.if_else(s < t, s, 0.5 * t),
              lambda s, t: ca.if_else(ca.logic_and(s < 1, t > 0), s, -t),
              lambda s, t: ca.if_else(ca.logic_not(s > 0.3), t, s * t), ca.copysign,
              lambda s, t: ca.fmod(s, 0.7), lambda s, t: ca.remainder(s, 1 + t**2),
              lambda s, t: ca.power(1 + s**2, ca.tanh(t)),
              lambda s, t: ca.if_else(s < t, s, 0) + ca.if_else(t <= s, 0.5 * t, 0),
              lambda s, t: ca.if_else(ca.sqrt(s) < 1, t, 0) + ca.if_else(1 <= ca.sqrt(s), s, 0),
              lambda s, t: ca.if_else(s == t, s, 0) + ca.if_else(s != t, t - 1, 0)]  # fmt: skip
    if rng.random() < 0.4:
        return unary[int(rng.integers(len(unary)))](a)
    return binary[int(rng.integers(len(binary)))](a, b)


def test_random_expressions_of_every_operation_enclose_their_values():
    """Nested expressions, where CasADi shares and reuses registers and joins if_else
    halves inside other operations: the bounds hold CasADi's value at every sampled
    point, in NumPy and in C."""
    rng = np.random.default_rng(2026)
    x = ca.SX.sym("x", 3)
    joins, unknowns = 0, []
    for _ in range(20):
        fn = ca.Function("f", [x], [ca.vertcat(*(random_expression(rng, x, 4) for _ in range(3)))])
        joins += len(IntervalFunction(fn)._joins)
        lo = rng.uniform(-2, 2, (1500, 3))
        lo[:400] = np.round(lo[:400])  # conditions met with equality
        hi = lo + rng.choice([0.0, 0.1, 1.0, 3.0], (1500, 3))
        point = lo + rng.random((1500, 3)) * (hi - lo)
        point[:300] = lo[:300]
        value = np.asarray(fn.map(len(point))(point.T)).T
        for evaluator in evaluators():
            with np.errstate(all="ignore"):
                blo, bhi = evaluator(fn)(lo, hi)
            inside = (blo <= value) & (value <= bhi)
            unknown = np.isnan(blo) & np.isnan(bhi)  # may be NaN somewhere: never decided
            assert (inside | unknown).all(), (evaluator.__name__, fn)
            assert unknown[np.isnan(value)].all(), (evaluator.__name__, fn)
            unknowns.append(unknown.mean())
    # bounds, not NaN, for most boxes: the test can fail. 5.7% are unknown here: the boxes
    # that may hold a NaN (0 / 0, 0 * inf, a root below 0...), which had [-inf, inf], or a
    # finite range made of it by a bounded operation, before no range could stand for NaN
    assert joins > 10 and np.mean(unknowns) < 0.06  # 5.7% on this seed


def test_fmod_and_remainder_by_a_constant_are_exact_on_one_branch():
    """A constant period (a wrapped angle) and a box on one branch, far from 0: the bounds
    are the values at the box's ends; across a jump, the whole branch range."""
    for fn_of, period, low in ((ca.remainder, 2 * np.pi, -np.pi), (ca.fmod, 0.75, 0.0)):
        fn = ca.Function("wrap", [_x], [fn_of(_a, period)])
        lo, hi = np.array([[100.1, 0.0], [100.0, 0.0]]), np.array([[100.2, 0.0], [104.0, 0.0]])
        ends = np.asarray(fn.map(2)(np.vstack([lo, hi]).T)).ravel()
        for evaluator in evaluators():
            blo, bhi = evaluator(fn)(lo, hi)
            assert (blo[0, 0], bhi[0, 0]) == (ends[0], ends[2])  # one branch: exact
            assert bhi[0, 0] - blo[0, 0] < 0.1 + 1e-12
            assert blo[1, 0] <= low and bhi[1, 0] >= low + period - 1e-9  # across jumps


def integrator(phi_of):
    """x_dot = u, |u| <= 1, and phi = phi_of(x)."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=u, u_min=[-1], u_max=[1])
    return StateIndex(system, [phi_of(x[0])])


# (phi, box, an eta it is proved for, one it is refuted for); the margin is
# eta phi - |phi'|, so each eta's verdict follows from phi and phi' at the box's edge
INDEXES = {
    "wrapped heading": (lambda t: ca.remainder(t, 2 * np.pi) - 2, (-10.0, 10.0), 0.5, 1.0),
    "asinh": (lambda t: ca.asinh(t) - 1, (0.0, 5.0), 0.1, 0.3),
    "erf": (lambda t: ca.erf(t) - 0.5, (-1.0, 1.5), 0.2, 0.4),
    "floor": (lambda t: 0.5 * ca.floor(t) + 0.5 * t - 1.5, (0.0, 4.0), 0.1, 0.3),
    "power": (lambda t: ca.power(2.0 + 0 * t, t) - 2, (0.0, 4.0), 0.5, 1.0),
}


@pytest.mark.parametrize("name", sorted(INDEXES))
def test_indices_of_the_newer_operations_are_proved_and_refuted_as_the_lp_says(name):
    phi_of, box, eta_proved, eta_refuted = INDEXES[name]
    index = integrator(phi_of)
    region = ([box[0]], [box[1]])
    proved = certify(index, region, None, eta=eta_proved, max_boxes=20_000)
    assert proved.status == "proved", (name, proved.boxes)
    assert sampled_ok(index, eta_proved, region, n=400)
    refuted = certify(index, region, None, eta=eta_refuted, max_boxes=20_000)
    assert refuted.status == "refuted"
    x, _ = refuted.counterexample
    assert lp_violation(index, eta_refuted, x) > 0


def test_a_power_with_an_infinite_or_nan_exponent_bounds_nothing():
    """x^inf is 0 below |x| = 1 and inf above, x^nan NaN: the bounds are unknown for an
    exponent that is not a finite number (the C evaluator once gave [inf, inf] over
    [-2, 3], where x^inf is 0 at 0.5)."""
    lo, hi = np.array([[-2.0, 0.0]]), np.array([[3.0, 0.0]])
    for exponent in (np.inf, -np.inf, np.nan):
        fn = ca.Function("p", [_x], [_a**exponent])
        for evaluator in evaluators():
            blo, bhi = evaluator(fn)(lo, hi)
            assert np.isnan(blo[0, 0]) and np.isnan(bhi[0, 0]), (exponent, evaluator.__name__)


def certify_random_indices(seed, n, everywhere=False):
    """Certify n random indices and drifts built of every operation, on random boxes: each
    "proved" must hold at sampled states by the filter's exact LP (SSA's, or with
    ``everywhere`` the CBF's, at every state), and each "refuted" come with a state where
    that LP finds no safe control. Returns the verdicts."""
    rng = np.random.default_rng(seed)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    verdicts = []
    for _ in range(n):
        drift = 0.3 * ca.tanh(ca.vertcat(*(random_expression(rng, x, 2) for _ in range(2))))
        system = ControlAffineSystem.from_dynamics(
            x, u, x_dot=drift + u, u_min=[-1, -1], u_max=[1, 1]
        )
        phi = random_expression(rng, x, 3)
        lo = rng.uniform(-2, 1, 2)
        box = (lo.tolist(), (lo + rng.uniform(0.3, 1.5, 2)).tolist())
        samples = np.asarray(ca.Function("phi", [x], [phi]).map(64)(rng.uniform(*box, (64, 2)).T))
        if not np.isfinite(samples).all() or not ca.depends_on(phi, x):
            continue
        try:  # phi >= 0 on part of the box
            index = StateIndex(system, [phi - float(np.median(samples))])
        except RelativeDegreeError:  # a phi of floor or sign alone: L_g phi is 0
            continue
        eta = float(rng.choice([0.1, 0.5, 2.0]))
        filt = CBF(index, gamma=eta) if everywhere else SSA(index, eta)
        try:
            cert = certify(index, box, None, eta=eta, everywhere=everywhere, max_boxes=3_000)
        except UndefinedIndexError:  # NaN at a state of the claim: no claim to make
            continue
        if cert.status == "proved":
            points = [np.asarray(box[0]), np.asarray(box[1]), *rng.uniform(*box, (200, 2))]
            worst = max(violation(filt, p, np.zeros(0)) for p in points)
            assert worst <= 1e-9, (phi, box, eta, everywhere)
        elif cert.status == "refuted":
            assert violation(filt, cert.counterexample[0], np.zeros(0)) > 0, (phi, box, eta)
        verdicts.append(cert.status)
    return verdicts


@pytest.mark.parametrize("everywhere", [False, True], ids=["ssa", "cbf"])
def test_random_indices_of_every_operation_are_never_falsely_proved(everywhere):
    verdicts = certify_random_indices(seed=15, n=24, everywhere=everywhere)
    assert verdicts.count("proved") >= 3 and verdicts.count("refuted") >= 3, verdicts  # can fail
