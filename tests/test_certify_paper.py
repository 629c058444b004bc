"""The paper's claims decided: on the paper's bounds (the command line's
defaults) k = 4 is proved, and so is the boundary claim of the paper's k = 1 with eta 0;
with obstacles as fast as the robot no index of the family holds (the state by hand).
And the search rules that made them decidable, each with a test that failed before."""

import math
import shutil

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safefilter import SSA, ControlAffineSystem, ObstacleModel, SafetyIndex
from verify import falsify
from verify.__main__ import PROVED, REFUTED, _parser, build_claim, main
from verify.bounds import NumpyStep, gradient_function
from verify.certify import certify, margin_function
from verify.falsify import violation
from verify.interval import IntervalFunction

needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")


def cli_claim(*argv):
    args = _parser().parse_args(["certify", *argv])
    return args, build_claim(args)


@needs_cc
@pytest.mark.slow
def test_k4_is_proved_on_the_papers_bounds_and_sampling_agrees(capsys):
    assert main(["certify", "--k", "4"]) == PROVED
    out = capsys.readouterr().out
    assert "one_step model" in out and "|v_obstacle| <= 0.015" in out  # the defaults
    args, (_, _, index, x_box, o_box, where) = cli_claim("--k", "4")
    found = falsify(SSA(index, args.eta), x_box, o_box, where=where, samples=5000, seed=3)
    assert not found.found and found.slack < 0


@needs_cc
def test_the_boundary_claim_with_eta_0_is_proved_on_the_papers_bounds(capsys):
    argv = ["certify", "--boundary", "1e-3", "--eta", "0", "--robot-model", "continuous"]
    assert main(argv) == PROVED


@pytest.mark.parametrize("k", [0.5, 1.0, 4.0, 16.0])
@pytest.mark.parametrize("d_min", [0.06, 0.12])
def test_no_index_of_the_family_holds_when_an_obstacle_matches_the_robots_top_speed(k, d_min):
    """By hand: the robot at its velocity bound (-0.02, -0.02), the obstacle at the same
    velocity behind it, closer than d_min. Then d_dot = 0 and L_f phi = 0, U(x) = [0,
    0.04]^2, and L_g phi = -(2d + k) n has both entries > 0 (n points from the obstacle to
    the robot), so the best control is u = 0 and phi_dot = 0 > -eta phi: no control."""
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02, one_step=True)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), d_min=d_min, k=k)
    d = 0.9 * d_min
    x = np.array([0.0, 0.0, -0.02, -0.02])
    o = np.array([d / math.sqrt(2), d / math.sqrt(2), -0.02, -0.02])
    eta = 0.5
    phi = d_min**2 - d**2
    assert violation(SSA(index, eta), x, o) == pytest.approx(eta * phi, rel=1e-9)


def test_no_index_of_the_family_is_proved_at_that_speed(capsys):
    assert main(["certify", "--k", "4", "--obstacle-speed", "0.02"]) == REFUTED


def test_the_margins_gradient_is_bounded_through_its_kinks():
    """The margin is a min over each control's bounds; CasADi's own derivative of fmin
    divides by an interval through 0 there, so its enclosure was [-inf, inf] on most boxes
    near the claim's boundary and the centred form never applied to the margin."""
    args, (_, _, index, x_box, o_box, where) = cli_claim("--k", "4")
    fn = margin_function(index, args.eta, where)
    rng = np.random.default_rng(0)
    base = np.array([0, 0, -0.02, -0.02, 0.03, 0.0, -0.015, -0.015])
    span = np.array([0, 0, 0.04, 0.04, 0.15, 0.15, 0.03, 0.03])
    los = base + span * rng.random((400, 8)) * 0.9
    his = los + span / 16
    old = IntervalFunction(gradient_function(index, fn, kinks=False))(los, his)
    new = IntervalFunction(gradient_function(index, fn))(los, his)
    unbounded = ~np.isfinite(old[0][:, 8:]).all(axis=1)
    assert unbounded.sum() >= 20  # 33 of these 400 boxes
    assert np.isfinite(new[0]).all() and np.isfinite(new[1]).all()
    # on those boxes it encloses the slopes between sampled points (a mean-value check)
    mf = fn.map(2)
    for j in np.flatnonzero(unbounded)[:20]:
        lo, hi = los[j], his[j]
        for _ in range(30):
            a, b = lo + (hi - lo) * rng.random(8), lo + (hi - lo) * rng.random(8)
            i = int(rng.integers(2, 8))
            b[:i], b[i + 1 :] = a[:i], a[i + 1 :]  # a segment along one side
            vals = np.asarray(mf(np.c_[a[:4], b[:4]], np.c_[a[4:], b[4:]]))
            slope = (vals[1, 1] - vals[1, 0]) / (b[i] - a[i])
            assert new[0][j, 8 + i] - 1e-9 <= slope <= new[1][j, 8 + i] + 1e-9


def test_a_box_on_phi_0_open_through_its_margin_is_split_where_the_margin_changes():
    """A box found open after 3M boxes before: phi is 0 across it and does not depend on
    v_y or the obstacle's v_y (it sits on o_y = 0), while its margin does. Split by phi's
    smear it was halved on sides of width 1e-15 and less, for ever."""
    args, (_, _, index, _, _, where) = cli_claim("--k", "4")
    fn = margin_function(index, args.eta, where)
    lo = np.array([0.0, 0.0, -0.0125, -0.01, 0.050625, 0.0, -0.013125, -0.0075])
    hi = np.array([0.0, 0.0, -0.0125, 0.0, 0.050625, 5e-15, -0.013125, 0.0])
    scale = np.r_[1, 1, 0.04, 0.04, 0.18, 0.18, 0.03, 0.03]
    free = np.r_[0, 0, 1, 1, 1, 1, 1, 1].astype(bool)
    step = NumpyStep(fn, gradient_function(index, fn))
    _, now = step.step(lo[None], hi[None], scale, free)
    _, before = step.step(lo[None], hi[None], scale, free, phi_only=True)
    split = lambda r: int(np.flatnonzero(r["left_hi"][0] != r["hi"][0])[0])  # noqa: E731
    assert split(before) == 5 and split(now) in (3, 7)


def test_a_box_too_narrow_to_halve_is_set_aside_as_undecided():
    """The region is one ulp wide where the margin is 0: no side can be halved, and the
    search says unknown at once with that box, instead of splitting it into copies of
    itself until the budget ends."""
    system = ControlAffineSystem.double_integrator(1, u_max=1.0, v_max=None)
    obstacle = ObstacleModel.constant_velocity(1)
    p = system.state[0] - obstacle.state[0]
    v = system.state[1] - obstacle.state[1]
    index = SafetyIndex(system, obstacle, 3.0 - p - v)  # margin = -v + (3 - v) - 1: 0 at v 1
    x_box = ([0.0, 1.0], [0.0, math.nextafter(1.0, 2.0)])
    cert = certify(index, x_box, ([0.0, 0.0], [0.0, 0.0]), 1.0, max_boxes=100_000)
    assert cert.status == "unknown" and cert.boxes < 10
    assert len(cert.undecided) == 1 and cert.undecided[0][1][1] == x_box[1][1]


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    coef=st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6),
    centre=st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
    half=st.floats(0.01, 0.5),
)
def test_the_kinked_gradient_encloses_every_slope_of_a_function_with_kinks(coef, centre, half):
    """The mean-value form needs the gradient's enclosure to contain the slope between any
    two points of the box along a side, kinks (fmin, fmax, fabs) included."""
    from verify.bounds import _kink_form

    x = ca.SX.sym("x", 2)
    a, b, c, d, e, g = coef
    f = (
        ca.fmin(a * x[0] + b * x[1] ** 2, c * x[1] - x[0])
        + ca.fmax(d * x[0] * x[1], e)
        + g * ca.fabs(x[0] - x[1])
    )
    fn = ca.Function("f", [x], [f])
    grad = ca.Function("g", [x], [ca.densify(ca.jacobian(_kink_form(fn, [x]), x))])
    lo, hi = np.array(centre) - half, np.array(centre) + half
    glo, ghi = IntervalFunction(grad)(lo[None], hi[None])
    rng = np.random.default_rng(0)
    for _ in range(50):
        p, q = lo + (hi - lo) * rng.random(2), lo + (hi - lo) * rng.random(2)
        i = int(rng.integers(0, 2))
        q[1 - i] = p[1 - i]
        if q[i] == p[i]:
            continue
        slope = (float(fn(q)) - float(fn(p))) / (q[i] - p[i])
        tol = 1e-9 * (1 + abs(slope))
        assert glo[0, i] - tol <= slope <= ghi[0, i] + tol
