"""The certificate reads the control set exactly: it never proves a false claim.

Each "proved" here is checked against the filter's own exact LP on sampled states; a
sampled state with no safe control under a "proved" verdict is a failure.
"""

import casadi as ca
import numpy as np
import pytest
from conftest import lp_violation
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safefilter import ControlAffineSystem, ObstacleModel, SafetyIndex
from verify.certify import UnsupportedControlSet, certify
from verify.interval import IntervalFunction

INF = float("inf")


def line_system(rows, u_max=1.0):
    """1-D double integrator, state (p, v), control u in [-u_max, u_max] and ``rows`` of
    ``(coefficient, lower(v), upper(v))`` as ``lower <= coefficient * u <= upper``."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    v = x[1]
    blocks = [
        (ca.SX(lo(v) if callable(lo) else lo), ca.SX(c), ca.SX(hi(v) if callable(hi) else hi))
        for c, lo, hi in rows
    ]
    return ControlAffineSystem.from_dynamics(
        x, u, ca.vertcat(x[1], u[0]), -u_max, u_max, input_constraints=blocks,
        position=x[:1], velocity=x[1:],
    )  # fmt: skip


def test_two_rows_on_one_control_are_both_read():
    """U(x) = [0.5, 1] from two rows; phi the relative velocity: false wherever phi > 0."""
    system = line_system([(1.0, 0.5, INF), (1.0, -INF, 1.0)])
    obstacle = ObstacleModel.constant_velocity(1)
    x, o = system.state, obstacle.state
    index = SafetyIndex(system, obstacle, x[1] - o[1])
    cert = certify(index, ([0, -1], [0, 1]), ([0, 0], [0, 0]), 0.5, max_boxes=10_000)
    assert cert.status == "refuted"
    cx, co = cert.counterexample
    assert lp_violation(index, 0.5, cx, co) >= 0.5  # u >= 0.5 where u <= -phi / 2 is needed


def test_a_coefficient_near_one_is_not_taken_for_one():
    """1.00001 u <= 0.25: the best control is 0.2499975, short of the 0.25 needed by 2.5e-6."""
    system = line_system([(1.00001, -INF, 0.25)])
    obstacle = ObstacleModel.constant_velocity(1)
    x, o = system.state, obstacle.state
    index = SafetyIndex(system, obstacle, -(x[1] - o[1]))  # phi = -v in [0, 0.5]
    cert = certify(index, ([0, -0.5], [0, 0.0]), ([0, 0], [0, 0]), 0.5, max_boxes=200_000)
    assert cert.status == "refuted"
    assert 0 < cert.violation < 3e-6
    assert lp_violation(index, 0.5, *cert.counterexample) > 0


def test_two_identity_blocks_on_two_controls():
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=None)
    x = system.state
    both = ControlAffineSystem(
        x, system.f, system.g, system.u_min, system.u_max,
        input_constraints=[
            (-0.02 - x[2:], ca.SX.eye(2), 0.02 - x[2:]),
            (ca.SX([-0.01, -0.01]), ca.SX.eye(2), ca.SX([0.01, 0.01])),
        ],
        position=x[:2], velocity=x[2:],
    )  # fmt: skip
    obstacle = ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(both, obstacle, 0.12, 1.0)
    o = obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    cert = certify(
        index, ([0, 0, -0.02, -0.02], [0, 0, 0.02, 0.02]),
        ([-0.18, -0.18, -0.02, -0.02], [0.18, 0.18, 0.02, 0.02]), 0.5,
        where=[d - 0.03, 0.18 - d], max_boxes=200_000,
    )  # fmt: skip
    assert cert.status == "refuted"  # |u| <= 0.01 is far too little authority
    assert lp_violation(index, 0.5, *cert.counterexample) > 0


def test_coupled_or_state_dependent_rows_are_refused():
    obstacle = ObstacleModel.constant_velocity(2)
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    rotated = ControlAffineSystem.from_dynamics(
        x, u, ca.vertcat(x[2], x[3], u[0], u[1]), -0.04, 0.04,
        input_constraints=[(ca.SX(-0.03), ca.SX([[0.6, 0.8]]), ca.SX(0.03))],
        position=x[:2], velocity=x[2:],
    )  # fmt: skip
    with pytest.raises(UnsupportedControlSet, match="couples controls"):
        certify(SafetyIndex.distance(rotated, obstacle, 0.12, 1.0), ([0] * 4, [0] * 4),
                ([0] * 4, [0] * 4), 0.5)  # fmt: skip
    scaled = ControlAffineSystem.from_dynamics(
        x, u, ca.vertcat(x[2], x[3], u[0], u[1]), -0.04, 0.04,
        input_constraints=[(ca.SX(-0.03), ca.horzcat(1 + x[2] ** 2, 0), ca.SX(0.03))],
        position=x[:2], velocity=x[2:],
    )  # fmt: skip
    with pytest.raises(UnsupportedControlSet, match="state-dependent coefficient"):
        certify(SafetyIndex.distance(scaled, obstacle, 0.12, 1.0), ([0] * 4, [0] * 4),
                ([0] * 4, [0] * 4), 0.5)  # fmt: skip


COEFFS = st.sampled_from([1.0, -1.0, 0.5, -2.0, 1.00001, 3.0])
BOUND = st.one_of(
    st.none(), st.tuples(st.floats(-1.0, 1.0), st.floats(-0.6, 0.6))
)  # None: unbounded; (slope, offset): slope * v + offset


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
@given(
    rows=st.lists(st.tuples(COEFFS, BOUND, BOUND), min_size=0, max_size=3),
    k=st.floats(0.2, 2.0),
    u_max=st.floats(0.2, 1.5),
)
def test_proved_means_no_sampled_state_lacks_a_safe_control(rows, k, u_max):
    built = []
    for c, lo, hi in rows:
        lower = -INF if lo is None else (lambda v, s=lo: s[0] * v + s[1])
        upper = INF if hi is None else (lambda v, s=hi: s[0] * v + s[1] + 0.3)
        built.append((c, lower, upper))
    system = line_system(built, u_max=u_max)
    obstacle = ObstacleModel.constant_velocity(1)
    x, o = system.state, obstacle.state
    index = SafetyIndex(system, obstacle, 0.1 - (x[0] - o[0]) - k * (x[1] - o[1]))
    box_x, box_o = ([0, -0.5], [0, 0.5]), ([-0.3, -0.2], [0.3, 0.2])
    cert = certify(index, box_x, box_o, 0.5, max_boxes=20_000)
    if cert.status == "refuted":
        assert lp_violation(index, 0.5, *cert.counterexample) > 0
        return
    if cert.status != "proved":
        return
    rng = np.random.default_rng(0)
    for _ in range(400):
        xs = rng.uniform(box_x[0], box_x[1])
        os_ = rng.uniform(box_o[0], box_o[1])
        assert lp_violation(index, 0.5, xs, os_) <= 1e-9, (xs, os_)


def test_interval_comparisons_and_negative_powers_are_sound():
    x = ca.SX.sym("x", 2)
    exprs = [
        # uses OP_LE; CasADi's derivative of fmin divides by a sum of indicators, [0, 2]
        # on boxes that straddle x0 = x1, where 0 / 0 is possible: unknown there
        ca.jacobian(ca.fmin(x[0], x[1]) ** 2 + ca.fmax(x[0], 0.1), x),
        (x[0] <= x[1]) * x[0] + (x[1] < x[0]) * 2.0,
        x[0] ** -0.5 + x[1] ** -2,
        ca.if_else(x[0] < x[1], x[0] * 3, 0),
    ]
    rng = np.random.default_rng(1)
    for i, e in enumerate(exprs):
        fn = ca.Function("f", [x], [ca.vec(e)])
        ifn = IntervalFunction(fn)
        lo = rng.uniform(0.05, 2.0, (200, 2))
        hi = lo + rng.uniform(0, 1.0, (200, 2))
        olo, ohi = ifn(lo, hi)
        unknown = np.isnan(olo) & np.isnan(ohi)
        assert unknown.mean() < (0.5 if i == 0 else 1e-9), (e, unknown.mean())
        for _ in range(20):
            pt = rng.uniform(lo, hi)
            val = np.asarray(fn.map(200)(pt.T)).T
            assert np.all(unknown | ((val >= olo - 1e-12) & (val <= ohi + 1e-12)))
