"""L_f phi and L_g phi against central finite differences of phi along the closed loop."""

import casadi as ca
import numpy as np
import pytest

from safefilter import (
    ControlAffineSystem,
    IndexDefinitionError,
    ObstacleModel,
    RelativeDegreeError,
    SafetyIndex,
)


def _fd_phi_dot(index: SafetyIndex, x, o, u, h=1e-6, move_obstacle=True):
    sys, obs = index.system, index.obstacle
    phi = ca.Function("phi", [sys.state, obs.state], [index.phi])
    xdot_fn = ca.Function("xd", [sys.state], [sys.f, sys.g])
    odot_fn = ca.Function("od", [obs.state], [obs.state_dot])
    f, g = (np.asarray(a) for a in xdot_fn(x))
    xdot = f[:, 0] + g @ u
    odot = np.asarray(odot_fn(o))[:, 0] if move_obstacle else 0 * o
    plus = float(phi(x + h * xdot, o + h * odot))
    minus = float(phi(x - h * xdot, o - h * odot))
    return (plus - minus) / (2 * h)


def _check_against_fd(index, states, move_obstacle=True):
    rng = np.random.default_rng(1)
    for x, o in states:
        u = rng.uniform(index.system.u_min, index.system.u_max)
        phi, lf, lg = index.evaluate(x, o[None, :])
        expected = _fd_phi_dot(index, x, o, u, move_obstacle=move_obstacle)
        assert lf[0] + lg[0] @ u == pytest.approx(expected, rel=1e-6, abs=1e-9)


def test_paper_index_matches_finite_differences(paper_index):
    rng = np.random.default_rng(0)
    states = [
        (
            np.r_[rng.uniform(-1, 1, 2), rng.uniform(-0.02, 0.02, 2)],
            np.r_[rng.uniform(-1, 1, 2), rng.uniform(-0.02, 0.02, 2)],
        )
        for _ in range(50)
    ]
    _check_against_fd(paper_index, states)


def test_unicycle_index_matches_finite_differences(unicycle_index):
    rng = np.random.default_rng(2)
    states = [
        (
            np.r_[rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(-1, 1)],
            np.r_[rng.uniform(-1, 1, 2), rng.uniform(-0.5, 0.5, 2)],
        )
        for _ in range(50)
    ]
    _check_against_fd(unicycle_index, states)


def test_robot_only_ignores_obstacle_motion(paper_system, obstacle):
    index = SafetyIndex.distance(paper_system, obstacle, 0.12, 1.0, robot_only=True)
    full = SafetyIndex.distance(paper_system, obstacle, 0.12, 1.0)
    x, o = np.array([0.0, 0.0, 0.01, 0.0]), np.array([0.1, 0.05, -0.01, 0.003])
    _check_against_fd(index, [(x, o)], move_obstacle=False)
    assert index.evaluate(x, o[None])[1][0] != pytest.approx(full.evaluate(x, o[None])[1][0])


def test_distance_index_equals_the_paper_formula(paper_index):
    x, o = np.array([0.1, -0.2, 0.01, 0.02]), np.array([0.15, -0.1, -0.01, 0.0])
    rel_p, rel_v = x[:2] - o[:2], x[2:] - o[2:]
    d = np.linalg.norm(rel_p)
    expected = 0.12**2 - d**2 - 1.0 * rel_p @ rel_v / d
    assert paper_index.evaluate(x, o[None])[0][0] == pytest.approx(expected, rel=1e-14)


def test_index_without_control_in_derivative_is_rejected(paper_system, obstacle):
    x, o = paper_system.state, obstacle.state
    phi = 0.12**2 - ca.sumsqr(x[:2] - o[:2])
    with pytest.raises(RelativeDegreeError, match="d_dot"):
        SafetyIndex(paper_system, obstacle, phi)


def test_index_without_state_is_rejected(paper_system, obstacle):
    with pytest.raises(IndexDefinitionError, match="robot state"):
        SafetyIndex(paper_system, obstacle, ca.sumsqr(obstacle.state))


def test_index_with_foreign_symbol_is_rejected(paper_system, obstacle):
    k = ca.SX.sym("k")
    phi = -k * ca.sumsqr(paper_system.state)
    with pytest.raises(IndexDefinitionError, match="'k'"):
        SafetyIndex(paper_system, obstacle, phi)


def test_evaluate_is_vectorised_over_obstacles(paper_index):
    rng = np.random.default_rng(3)
    x, obs = np.array([0, 0, 0.01, 0]), rng.uniform(-0.2, 0.2, (7, 4))
    phi, lf, lg = paper_index.evaluate(x, obs)
    for i in range(7):
        p1, l1, g1 = paper_index.evaluate(x, obs[i : i + 1])
        assert (phi[i], lf[i]) == (p1[0], l1[0])
        np.testing.assert_array_equal(lg[i], g1[0])


def test_3d_double_integrator_index(obstacle):
    sys = ControlAffineSystem.double_integrator(dim=3, v_max=None)
    obs3 = ObstacleModel.constant_velocity(dim=3)
    index = SafetyIndex.distance(sys, obs3, d_min=0.5, k=2.0)
    rng = np.random.default_rng(4)
    states = [(rng.normal(size=6), rng.normal(size=6)) for _ in range(10)]
    _check_against_fd(index, states)
