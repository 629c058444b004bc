"""The interval certificate and the falsifier."""

import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from safefilter import CBF, SSA, ControlAffineSystem, ObstacleModel, SafetyIndex, StateIndex
from verify.certify import certify, margin_function
from verify.falsify import falsify, violation
from verify.interval import IntervalFunction


def paper(k=1.0, u_max=0.04, v_max=0.02):
    system = ControlAffineSystem.double_integrator(2, u_max=u_max, v_max=v_max)
    obstacle = ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=k)
    x, o = system.state, obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    return index, [d - 0.03, 0.18 - d]


ROBOT = ([0, 0, -0.02, -0.02], [0, 0, 0.02, 0.02])
OBST = ([-0.18, -0.18, -0.02, -0.02], [0.18, 0.18, 0.02, 0.02])


def test_paper_index_with_paper_bounds_is_refuted():
    index, where = paper()
    cert = certify(index, ROBOT, OBST, 0.5, where=where)
    assert cert.status == "refuted"
    x, o = cert.counterexample
    assert violation(SSA(index, 0.5), x, o) > 0  # the filter's own LP: no safe control
    assert 0.03 <= np.linalg.norm(x[:2] - o[:2]) <= 0.18 and cert.violation > 0


def test_invalid_gain_is_refuted():
    index, where = paper(k=0.05, v_max=None)
    cert = certify(
        index,
        ([0, 0, -0.04, -0.04], [0, 0, 0.04, 0.04]),
        ([-0.18, -0.18, 0, 0], [0.18, 0.18, 0, 0]),
        0.5,
        where=where,
    )
    assert cert.status == "refuted"
    assert violation(SSA(index, 0.5), *cert.counterexample) > 0


def test_valid_index_is_proved_and_sampling_agrees():
    index, _ = paper(u_max=0.1, v_max=None)
    x, o = index.system.state, index.obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    where = [d - 0.03, 0.3 - d]
    box_x, box_o = (
        ([0, 0, -0.05, -0.05], [0, 0, 0.05, 0.05]),
        ([-0.3, -0.3, 0, 0], [0.3, 0.3, 0, 0]),
    )
    cert = certify(index, box_x, box_o, 0.5, where=where)
    assert cert.status == "proved" and cert.proved_fraction == 1.0
    res = falsify(SSA(index, 0.5), box_x, box_o, where=where, samples=500, refine=50)
    assert not res.found


def test_budget_exhausted_is_unknown_with_the_open_boxes():
    index, where = paper(u_max=0.1, v_max=None)
    seen = []
    cert = certify(
        index,
        ([0, 0, -0.05, -0.05], [0, 0, 0.05, 0.05]),
        ([-0.3, -0.3, 0, 0], [0.3, 0.3, 0, 0]),
        0.5,
        where=where,
        max_boxes=2000,
        batch=500,
        progress=seen.append,
    )
    assert cert.status == "unknown" and cert.boxes == 2000
    assert cert.undecided and 0 <= cert.proved_fraction < 1
    counts = [p["boxes"] for p in seen]
    assert counts == sorted(counts) and counts[-1] == 2000  # progress after every step
    assert all(p["frontier"] > 0 for p in seen)


def test_falsify_finds_the_papers_counterexamples():
    index, where = paper()
    res = falsify(SSA(index, 0.5), ROBOT, OBST, where=where, samples=1000, seed=1)
    assert res.found and violation(SSA(index, 0.5), res.x, res.o) == res.slack


def test_cli_reports_the_outcome():
    out = subprocess.run(
        [sys.executable, "-m", "verify", "certify", "--k", "0.05", "--v-max", "0"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 1, out.stderr  # 1: refuted (see python -m verify --help)
    assert "refuted" in out.stdout and "counterexample" in out.stdout


# -- interval arithmetic is sound ---------------------------------------------------------
_x = ca.SX.sym("x", 3)
_EXPR = ca.vertcat(
    _x[0] * _x[1] - _x[2] / (1.5 + _x[1] ** 2),
    ca.sqrt(_x[0] ** 2 + _x[2] ** 2),
    ca.sin(3 * _x[0]) * ca.cos(_x[1]),
    ca.fmin(_x[0], _x[1]) - ca.fabs(_x[2]) ** 3,
    ca.exp(_x[1]) * ca.sign(_x[0]) + ca.fmax(_x[2], 0.2),
    _x[0] ** 4 - _x[2] ** 2,
)
_FN = ca.Function("f", [_x], [_EXPR])
_IFN = IntervalFunction(_FN)
_bound = st.floats(-3, 3, allow_nan=False)


@given(
    lo=st.tuples(_bound, _bound, _bound),
    width=st.tuples(*[st.floats(0, 2)] * 3),
    t=st.tuples(*[st.floats(0, 1)] * 3),
)
def test_interval_bounds_contain_every_value(lo, width, t):
    lo = np.array(lo)
    hi = lo + np.array(width)
    point = lo + np.array(t) * (hi - lo)
    ilo, ihi = _IFN(lo[None], hi[None])
    val = np.asarray(_FN(point)).ravel()
    assert np.all(ilo[0] <= val) and np.all(val <= ihi[0])


def test_unsupported_operation_is_named():
    y = ca.SX.sym("y")
    with pytest.raises(NotImplementedError, match="OP_ERFINV.*rewrite the index without it"):
        IntervalFunction(ca.Function("g", [y], [ca.erfinv(y)]))


def test_margin_function_matches_the_filter_rows():
    index, where = paper()
    fn = margin_function(index, 0.5, where)
    x, o = np.array([0.0, 0.0, 0.01, -0.005]), np.array([0.05, 0.08, -0.01, 0.0])
    phi, margin = np.asarray(fn(x, o)).ravel()[:2]
    c, _, _ = SSA(index, 0.5).constraints(x, o[None])
    lo = np.maximum(c.u_min, -0.02 - x[2:])
    hi = np.minimum(c.u_max, 0.02 - x[2:])
    best = np.sum(np.minimum(c.safety_A[0] * lo, c.safety_A[0] * hi))
    assert margin == pytest.approx(best - c.safety_b[0], abs=1e-15)


def pushed(strength):
    """x_dot = u + strength exp(-(x + 1)^2), |u| <= 1, phi = x - 1: a drift toward the
    boundary that is strong at x = -1, inside the safe set, and weak at phi >= 0."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    drift = strength * ca.exp(-((x[0] + 1) ** 2))
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=u + drift, u_min=[-1], u_max=[1])
    return StateIndex(system, [x[0] - 1])


def test_everywhere_is_the_claim_a_cbf_needs():
    """At x = -1 the CBF row u + 3 <= 0.5 (1 - x) = 1 has no control in [-1, 1], though
    phi < 0 there: SSA's claim (phi >= 0 only) holds, the CBF's does not."""
    region, index = ([-3.0], [2.0]), pushed(3.0)
    assert certify(index, region, None, eta=0.5, max_boxes=20_000).status == "proved"
    cert = certify(index, region, None, eta=0.5, everywhere=True, max_boxes=20_000)
    assert cert.status == "refuted"
    x, o = cert.counterexample
    assert x[0] - 1 < 0  # inside the safe set
    assert violation(CBF(index, gamma=0.5), x, o) > 0  # the CBF's own LP finds no control
    assert violation(SSA(index, 0.5), x, o) == -np.inf  # SSA does not constrain it there
    assert falsify(CBF(index, gamma=0.5), region, None).found  # a state index: no o_box
    assert not falsify(SSA(index, 0.5), region, None).found
    with pytest.raises(ValueError, match="everywhere must be True or False"):
        certify(index, region, None, eta=0.5, everywhere="yes")


def test_everywhere_proves_a_cbf_that_is_feasible_at_every_state():
    region, index = ([-3.0], [2.0]), pushed(0.5)  # u = -1 gives phi_dot <= -0.5 everywhere
    cert = certify(index, region, None, eta=0.1, everywhere=True, max_boxes=20_000)
    assert cert.status == "proved"
    points = np.linspace(-3.0, 2.0, 401)[:, None]
    assert max(violation(CBF(index, gamma=0.1), p, np.zeros(0)) for p in points) <= 1e-9
    two_rows = StateIndex(index.system, [index.phi[0], -3.5 - index.system.state[0]])
    assert certify(two_rows, region, None, eta=0.1, everywhere=True).status == "proved"


@pytest.mark.parametrize("eta", ["0.5", None, float("nan"), float("inf"), [0.5], -1, True])
def test_a_bad_eta_is_named_before_anything_is_built(eta):
    with pytest.raises(ValueError, match=r"eta must be a finite number >= 0 .* got "):
        certify(pushed(0.5), ([-3.0], [2.0]), None, eta)


def test_a_one_state_region_may_be_given_as_two_numbers():
    assert certify(pushed(0.5), (-3.0, 2.0), None, 0.1, everywhere=True).status == "proved"


def test_falsify_checks_its_region_and_budget_as_certify_does():
    """A reversed or infinite box used to be sampled silently (or a NaN passed on to the
    filter); a bad budget failed in NumPy; an index in place of a filter, in an attribute."""
    filt = SSA(pushed(0.5), 0.5)
    for box, message in ((([2.0], [-1.0]), "lo <= hi"), (([-np.inf], [1.0]), "must be finite"),
                         ((["a"], [1.0]), r"each be \(lo, hi\)")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            falsify(filt, box, None)
    with pytest.raises(ValueError, match="samples must be an integer >= 1; got 0"):
        falsify(filt, ([-1.0], [2.0]), None, samples=0)
    with pytest.raises(TypeError, match="falsify needs a safety filter"):
        falsify(pushed(0.5), ([-1.0], [2.0]), None)
    assert not falsify(filt, (-1.0, 2.0), None).found  # two numbers bound one state


def test_side_conditions_may_be_one_column_and_bad_options_are_named():
    """where as one CasADi column counts entry by entry; a string, a matrix entry or an
    option of the wrong kind is named before anything is built."""
    index = pushed(0.5)
    x = index.system.state[0]
    column = certify(index, ([-3.0], [2.0]), None, 0.1, where=ca.vertcat(x + 3, 2 - x))
    assert column.status == "proved"
    for kwargs, error, message in (
        ({"where": "x > 0"}, TypeError, "where must be a list of CasADi expressions"),
        ({"where": [ca.vertcat(x, x)]}, ValueError, r"where\[0\] must be one expression"),
        ({"progress": 3}, TypeError, "progress must be a function"),
        ({"compiled": "yes"}, ValueError, "compiled must be True, False or None"),
        ({"max_open": 0}, ValueError, "max_open must be a positive integer"),
    ):
        with pytest.raises(error, match=message):
            certify(index, ([-3.0], [2.0]), None, 0.1, **kwargs)
