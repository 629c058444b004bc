"""certify_jointly: a filter's rows together, one control for all of them at each state."""

import casadi as ca
import numpy as np
import pytest

from examples import cruise_control
from safefilter import CBF, SSA, ControlAffineSystem, ObstacleModel, SafetyIndex, StateIndex
from safefilter.errors import UndefinedIndexError
from verify import certify, certify_filter, certify_jointly, falsify
from verify.certify import UnsupportedControlSet
from verify.falsify import violation


def line(u_box=1.0, **kw):
    """x_dot = u on a line, |u| <= u_box."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    return ControlAffineSystem.from_dynamics(x, u, x_dot=u, u_min=[-u_box], u_max=[u_box], **kw)


def no_control(filt, x, o=None):
    """The filter's own verdict at a state: it finds no control."""
    u_ref = np.zeros(filt.system.n_u)
    obstacles = (
        None if o is None or not filt.obstacle_indices else np.reshape(o, (-1, filt.n_obstacle))
    )
    return filt(x, obstacles, u_ref).status == "infeasible"


@pytest.mark.parametrize("kind", [SSA, CBF])
def test_rows_that_each_hold_can_still_conflict(kind):
    """x <= 1 and x >= 1.2: each row alone always has a control, but on [1, 1.2] both are
    constrained and ask for opposite ones."""
    system = line()
    below = StateIndex(system, [system.state[0] - 1], name="below")
    above = StateIndex(system, [1.2 - system.state[0]], name="above")
    filt = kind([below, above], 0.5)
    box = ([0.0], [2.0])
    assert certify_filter(filt, box).status == "proved"
    joint = certify_jointly(filt, box)
    assert joint.status == "refuted"
    x, o = joint.counterexample
    assert 1.0 <= x[0] <= 1.2 and o.size == 0 and joint.violation > 0
    assert no_control(filt, x)


@pytest.mark.parametrize("kind", [SSA, CBF])
def test_compatible_rows_are_proved(kind):
    system = line()
    below = StateIndex(system, [system.state[0] - 1], name="below")
    above = StateIndex(system, [0.2 - system.state[0]], name="above")
    joint = certify_jointly(kind([below, above], 0.5), ([0.0], [2.0]))
    assert joint.status == "proved" and joint.counterexample is None
    assert joint.proved_fraction == 1.0 and joint.boxes >= 1


def test_cruise_control_headway_and_a_minimum_speed():
    """The headway barrier and a minimum speed are each valid CBFs on their safe sets;
    together they are not where the leader drives slower than the minimum speed, and they
    are where it drives at least 1 m/s faster."""
    car = cruise_control.system()
    headway = cruise_control.headway(car)
    v_min = 10.0
    slow = StateIndex(car, [v_min - car.state[0]], name="min_speed")
    filt = CBF([headway, slow], gamma=cruise_control.GAMMA)
    safe = [-headway.phi[0], -slow.phi[0]]
    box = ([v_min, 0.0, 0.0], [30.0, 30.0, 200.0])
    assert certify_filter(filt, box, where=safe).status == "proved"
    joint = certify_jointly(filt, box, where=safe, max_boxes=50_000)
    assert joint.status == "refuted"
    x, _ = joint.counterexample
    assert x[1] < v_min and no_control(filt, x)  # a slow leader
    assert float(headway.evaluate(x)[0][0]) <= 0 and x[0] >= v_min  # in both safe sets
    faster = ([v_min, v_min + 1.0, 0.0], [30.0, 30.0, 200.0])
    assert certify_jointly(filt, faster, where=safe, max_boxes=50_000).status == "proved"


def test_an_obstacle_row_and_a_wall_row():
    """A robot on a line keeps 0.5 from an obstacle at p and stays below a wall at 1: with
    the obstacle left of the wall by less than 0.5 the robot can be pinned between them."""
    system = line()
    obstacle = ObstacleModel.constant_velocity(1)
    gap = system.state[0] - obstacle.state[0]
    avoid = SafetyIndex(system, obstacle, 0.25 - gap**2, name="avoid")
    wall = StateIndex(system, [system.state[0] - 1], name="wall")
    filt = SSA([avoid, wall], eta=0.5)
    far = [gap**2 - 0.01]  # where the robot is not on the obstacle (L_g phi = 0 there)
    x_box = ([-1.0], [1.2])
    pinned = certify_jointly(filt, x_box, ([0.55, 0.0], [0.7, 0.0]), where=far)
    assert pinned.status == "refuted"
    x, o = pinned.counterexample
    assert 0.55 <= o[0] <= 0.7 and no_control(filt, x, o)
    clear = certify_jointly(filt, x_box, ([-0.6, 0.0], [-0.4, 0.0]), where=far)
    assert clear.status == "proved"


@pytest.mark.slow
def test_two_obstacles_at_once():
    """One obstacle within 0.6 of the robot always leaves it a way out; two, one on each
    side, can close it: ``obstacles=2`` searches both obstacles' states at once."""
    system = line()
    obstacle = ObstacleModel.constant_velocity(1)
    gap = system.state[0] - obstacle.state[0]
    filt = SSA(SafetyIndex(system, obstacle, 0.25 - gap**2, name="avoid"), eta=0.5)
    x_box, o_box, far = ([-0.1], [0.1]), ([-0.6, 0.0], [0.6, 0.0]), [gap**2 - 0.01]
    assert certify_jointly(filt, x_box, o_box, where=far).status == "proved"
    two = certify_jointly(filt, x_box, o_box, where=far, obstacles=2)
    assert two.status == "refuted"
    x, o = two.counterexample
    p = o.reshape(2, 2)[:, 0]
    assert o.shape == (4,) and min(p) < x[0] < max(p)  # one on each side
    assert np.all(np.abs(x[0] - p) >= 0.1)  # each obstacle meets the side condition
    assert no_control(filt, x, o.reshape(2, 2))
    quick = falsify(filt, x_box, o_box, where=far, obstacles=2, seed=1)  # the sampling search
    assert quick.found and quick.o.shape == (4,) and no_control(filt, quick.x, quick.o)
    assert not falsify(filt, x_box, o_box, where=far, seed=1).found


def test_a_control_set_that_couples_the_controls():
    """u1 + u2 <= s: certify reads U(x) only as a box per control, the joint claim reads
    any input constraint; two rows each asking for one control >= 0.4 fit when s = 1 and
    not when s = 0.5."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)

    def filt(s):
        system = ControlAffineSystem.from_dynamics(
            x, u, x_dot=u, u_min=[-1, -1], u_max=[1, 1],
            input_constraints=[(ca.SX(-np.inf), ca.SX(np.ones((1, 2))), ca.SX(s))],
        )  # fmt: skip
        rows = StateIndex(system, [0.4 - system.state[0], 0.4 - system.state[1]], name="rows")
        return CBF(rows, gamma=1.0)

    box = ([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(UnsupportedControlSet):
        certify_filter(filt(1.0), box)
    assert certify_jointly(filt(1.0), box).status == "proved"
    tight = certify_jointly(filt(0.5), box)
    assert tight.status == "refuted" and no_control(filt(0.5), tight.counterexample[0])


def _random_filter(rng):
    """A planar robot x_dot = A x + B u, |u_i| <= 1, with three quadratic state rows."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    a, b = rng.normal(0, 0.5, (2, 2)), rng.normal(0, 1.0, (2, 2))
    system = ControlAffineSystem.from_dynamics(
        x, u, x_dot=ca.mtimes(ca.DM(a), x) + ca.mtimes(ca.DM(b), u), u_min=[-1, -1], u_max=[1, 1]
    )
    rows = []
    for _ in range(3):
        w, c, q = rng.normal(size=2), rng.normal(0, 0.5), rng.normal(0, 0.3)
        rows.append(w[0] * x[0] + w[1] * x[1] + c + q * x[0] * x[1])
    kind = [SSA, CBF][int(rng.integers(2))]
    return kind(StateIndex(system, rows, name="rows"), float(rng.uniform(0.1, 2.0)))


def test_verdicts_agree_with_the_filter_at_sampled_states():
    """On random filters: a proof leaves no sampled state where the filter finds no control;
    a counterexample is one where it finds none. Both verdicts come up."""
    verdicts = []
    box = ([-1.0, -1.0], [1.0, 1.0])
    for seed in range(16):
        rng = np.random.default_rng(seed)
        filt = _random_filter(rng)
        cert = certify_jointly(filt, box, max_boxes=20_000)
        verdicts.append(cert.status)
        if cert.status == "refuted":
            assert no_control(filt, cert.counterexample[0])
        elif cert.status == "proved":
            for z in rng.uniform(-1, 1, (300, 2)):
                assert not no_control(filt, z), (seed, z)
    assert {"proved", "refuted"} <= set(verdicts)


def test_bad_input_is_named():
    system = line()
    wall = StateIndex(system, [system.state[0] - 1], name="wall")
    with pytest.raises(ValueError, match="no per-obstacle index; pass o_box=None"):
        certify_jointly(SSA(wall, 0.5), ([0.0], [1.0]), ([0.0], [1.0]))
    with pytest.raises(ValueError, match="finite"):
        certify_jointly(SSA(wall, 0.5), ([0.0], [np.inf]))
    with pytest.raises(ValueError, match="max_boxes must be an integer"):
        certify_jointly(SSA(wall, 0.5), ([0.0], [1.0]), max_boxes=-1)
    with pytest.raises(ValueError, match="obstacles must be an integer >= 1"):
        certify_jointly(SSA(wall, 0.5), ([0.0], [1.0]), obstacles=0)
    with pytest.raises(ValueError, match="rows must be a mask of 1 booleans"):
        SSA(wall, 0.5).constraints([0.5], None, rows=[1])
    with pytest.raises(TypeError, match="needs a safety filter"):
        certify_jointly(wall, ([0.0], [1.0]))
    obstacle = ObstacleModel.constant_velocity(1)
    avoid = SafetyIndex(system, obstacle, 0.25 - (system.state[0] - obstacle.state[0]) ** 2)
    with pytest.raises(ValueError, match="pass o_box"):
        certify_jointly(SSA([avoid, wall], 0.5), ([0.0], [1.0]))


@pytest.mark.parametrize("kind", [SSA, CBF])
@pytest.mark.slow
def test_random_rows_of_every_operation_are_never_falsely_proved(kind):
    """Two random rows built of every operation the interval bounds read (jumps, kinks,
    transcendental functions) on a random box: a proof holds at sampled states and at the
    box's corners by the filter's exact LP, a counterexample is a state where it finds
    no control; both verdicts come up. In NumPy, to skip 120 compilations (the C bounds
    are checked against NumPy's operation by operation in test_certify_operations)."""
    from test_certify_operations import random_expression

    rng = np.random.default_rng(7)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    verdicts = []
    for _ in range(30):
        drift = 0.3 * ca.tanh(ca.vertcat(*(random_expression(rng, x, 2) for _ in range(2))))
        system = ControlAffineSystem.from_dynamics(
            x, u, x_dot=drift + u, u_min=[-1, -1], u_max=[1, 1]
        )
        lo = rng.uniform(-2, 1, 2)
        box = (lo, lo + rng.uniform(0.3, 1.5, 2))
        rows, grid = [], rng.uniform(*box, (64, 2)).T
        for _ in range(2):
            phi = random_expression(rng, x, 3)
            values = np.asarray(ca.Function("phi", [x], [phi]).map(64)(grid))
            if np.isfinite(values).all() and ca.depends_on(phi, x):
                rows.append(phi - float(np.median(values)))  # phi >= 0 on part of the box
        try:
            filt = kind(StateIndex(system, rows, name="rows"), float(rng.choice([0.1, 0.5, 2.0])))
            cert = certify_jointly(filt, box, max_boxes=1_000, compiled=False)
        except (ValueError, UndefinedIndexError):  # no rows, L_g phi = 0, or NaN in the box
            continue
        if cert.status == "proved":
            corners = np.array(np.meshgrid(*zip(*box, strict=True))).reshape(2, -1).T
            for z in [*corners, *rng.uniform(*box, (200, 2))]:
                assert violation(filt, z, np.zeros(0)) <= 1e-9, (rows, box, z)
        elif cert.status == "refuted":
            assert violation(filt, cert.counterexample[0], np.zeros(0)) > 0, (rows, box)
        verdicts.append(cert.status)
    assert verdicts.count("proved") >= 3 and verdicts.count("refuted") >= 3, verdicts


@pytest.mark.slow
def test_an_unknown_result_resumes_and_a_forged_one_is_refused():
    import dataclasses

    from verify.resume import ResumeError

    car = cruise_control.system()
    headway = cruise_control.headway(car)
    slow = StateIndex(car, [10.0 - car.state[0]], name="min_speed")
    filt = CBF([headway, slow], gamma=cruise_control.GAMMA)
    safe, box = [-headway.phi[0], -slow.phi[0]], ([10.0, 11.0, 0.0], [30.0, 30.0, 200.0])
    part = certify_jointly(filt, box, where=safe, max_boxes=500)
    assert part.status == "unknown" and part.token and part.undecided
    rest = certify_jointly(filt, box, where=safe, resume_from=part)
    assert rest.status == "proved" and rest.proved_fraction == 1.0
    forged = dataclasses.replace(part, undecided=part.undecided[1:])  # a box dropped
    with pytest.raises(ResumeError, match="token"):
        certify_jointly(filt, box, where=safe, resume_from=forged)
    ssa = SSA([headway, slow], eta=cruise_control.GAMMA)  # the same rows, SSA's claim
    with pytest.raises(ResumeError, match="another claim"):
        certify_jointly(ssa, box, where=safe, resume_from=part)
    with pytest.raises(ResumeError, match="another claim"):  # certify's claim is not this
        certify(headway, box, None, eta=1.0, everywhere=True, resume_from=part)
