import casadi as ca
import numpy as np
import pytest

from safefilter import (
    ConfigurationError,
    ControlAffineSystem,
    NotControlAffineError,
    ObstacleModel,
)


def test_from_dynamics_splits_f_and_g():
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    xd = ca.vertcat(ca.sin(x[1]) + x[0] * u[0], x[2] ** 2, u[1] - x[0] * u[0])
    sys = ControlAffineSystem.from_dynamics(x, u, xd, -1, 1)
    rng = np.random.default_rng(0)
    fn = ca.Function("xd", [x, u], [xd])
    for _ in range(20):
        xv, uv = rng.normal(size=3), rng.normal(size=2)
        f, g = (np.asarray(a) for a in sys.dynamics_fn(xv))
        np.testing.assert_allclose(f[:, 0] + g @ uv, np.asarray(fn(xv, uv))[:, 0], atol=1e-14)


def test_non_affine_dynamics_name_the_row():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    with pytest.raises(NotControlAffineError, match=r"x_dot\[1\]"):
        ControlAffineSystem.from_dynamics(x, u, ca.vertcat(x[1], ca.sin(u[0])), -1, 1)


def test_input_constraint_depending_on_control_is_rejected():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    with pytest.raises(NotControlAffineError, match="input_constraints"):
        ControlAffineSystem.from_dynamics(
            x, u, ca.vertcat(x[1], u[0]), -1, 1, input_constraints=[(-1, u[0], 1)]
        )


@pytest.mark.parametrize(
    "u_min, u_max, match",
    [
        ([1.0, 0.0], [0.0, 1.0], "exceeds"),
        ([0.0, 0.0, 0.0], [1.0, 1.0], "u_min"),
        ([np.nan, 0], [1, 1], "u_min"),
    ],
)
def test_bad_bounds(u_min, u_max, match):
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    with pytest.raises(ConfigurationError, match=match):
        ControlAffineSystem.from_dynamics(x, u, u, u_min, u_max)


def test_double_integrator_velocity_bound_rows():
    sys = ControlAffineSystem.double_integrator(dim=2, u_max=0.04, v_max=0.02)
    lower, a, upper = (np.asarray(v) for v in sys.input_constraint_fn([0, 0, 0.015, -0.02]))
    np.testing.assert_allclose(a, np.eye(2))
    np.testing.assert_allclose(lower[:, 0], [-0.035, 0.0])
    np.testing.assert_allclose(upper[:, 0], [0.005, 0.04])


def test_mx_state_is_rejected_with_advice():
    with pytest.raises(ConfigurationError, match="SX"):
        ControlAffineSystem(ca.MX.sym("x", 2), ca.SX.zeros(2), ca.SX.eye(2), -1, 1)


def test_obstacle_model_kinematics():
    obs = ObstacleModel.constant_velocity(dim=3)
    p, v = (np.asarray(a)[:, 0] for a in obs.kinematics_fn([1, 2, 3, 4, 5, 6]))
    np.testing.assert_array_equal(p, [1, 2, 3])
    np.testing.assert_array_equal(v, [4, 5, 6])
