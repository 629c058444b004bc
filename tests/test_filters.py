"""Each filter's laws on random and constructed scenes."""

import numpy as np
import pytest
from conftest import random_scene
from scipy.optimize import linprog

from safefilter import (
    CBF,
    SSA,
    AdaptedSSA,
    InputShapeError,
    LinearCBF,
    NonFiniteInputError,
    ProbabilisticShield,
    UndefinedIndexError,
)

QP_FILTERS = ["ssa", "adapted", "cbf", "linear_cbf"]


@pytest.fixture(scope="module")
def filters(paper_system, obstacle, paper_index):
    return {
        "ssa": SSA(paper_index, eta=0.5),
        "adapted": AdaptedSSA(paper_index, eta=0.5),
        "cbf": CBF(paper_index, gamma=0.5),
        "linear_cbf": LinearCBF(paper_system, obstacle, d_min=0.12, k=1.0, gamma=0.5),
        "shield": ProbabilisticShield(paper_index),
    }


def surrounded():
    """The robot at rest with four obstacles closing in from four sides."""
    x = np.zeros(4)
    s = 0.02
    obs = np.array([[0.05, 0, -s, 0], [-0.05, 0, s, 0], [0, 0.05, 0, -s], [0, -0.05, 0, s]])
    return x, obs


def exists_control(c):
    a = np.vstack([c.safety_A, c.hard_A])
    b = np.r_[c.safety_b, c.hard_b]
    res = linprog(
        np.zeros(a.shape[1]), A_ub=a, b_ub=b, bounds=[(None, None)] * a.shape[1], method="highs"
    )
    return res.status == 0


@pytest.mark.parametrize("name", QP_FILTERS)
def test_result_meets_every_constraint_it_reports_met(filters, name):
    f = filters[name]
    rng = np.random.default_rng(11)
    seen = set()
    for _ in range(300):
        x, obs = random_scene(rng, rng.integers(0, 6))
        u_ref = rng.uniform(-0.005, 0.005, 2)
        r = f(x, obs, u_ref)
        c, phi, active = f.constraints(x, obs)
        seen.add(r.status)
        np.testing.assert_array_equal(r.phi, phi)
        np.testing.assert_array_equal(r.active, active)
        assert np.all(np.isfinite(r.u))
        assert c.hard_violation(r.u) <= 1e-12
        if r.status == "infeasible":
            assert r.slack > 0 and not exists_control(c)
            assert c.safety_violation(r.u) == pytest.approx(r.slack, rel=1e-6, abs=1e-12)
        else:
            assert r.slack == 0.0
            assert c.safety_violation(r.u) <= 1e-12
        if r.status == "passthrough":
            assert np.array_equal(r.u, u_ref)
    assert {"passthrough", "projected"} <= seen


@pytest.mark.parametrize("name", ["ssa", "adapted", "shield"])
def test_passthrough_when_nothing_is_active(filters, paper_index, name):
    f = filters[name]
    x = np.array([0.0, 0.0, 0.0, 0.01])
    far = np.array([[0.5, 0.5, 0.0, 0.0], [0.3, -0.4, 0.01, 0.0]])
    assert np.all(paper_index.evaluate(x, far)[0] < 0)
    u_ref = np.array([0.003, -0.004])
    r = f(x, far, u_ref)
    assert r.status == "passthrough" and not r.active.any()
    assert np.array_equal(r.u, u_ref)
    empty = f(x, np.zeros((0, 4)), u_ref)
    assert empty.status == "passthrough" and empty.phi.shape == (0,)


def test_cbf_constrains_safe_obstacles_too(filters, paper_index):
    x = np.array([0.0, 0.0, 0.0, 0.01])
    obs = np.array([[0.0, 0.16, 0.0, 0.0]])
    assert paper_index.evaluate(x, obs)[0][0] < 0
    assert filters["cbf"](x, obs, [0, 0.005]).active.all()
    assert not filters["ssa"](x, obs, [0, 0.005]).active.any()


@pytest.mark.parametrize("name", QP_FILTERS + ["shield"])
def test_surrounded_robot_is_infeasible(filters, name):
    x, obs = surrounded()
    r = filters[name](x, obs, np.array([0.0, 0.005]))
    assert r.status == "infeasible" and r.slack > 0
    assert np.all(np.abs(r.u) <= 0.04)
    if name != "shield":
        c, _, _ = filters[name].constraints(x, obs)
        assert not exists_control(c)


def test_projection_is_minimal_for_one_active_constraint(filters, paper_index):
    """One active row, box not binding: u = u_ref - (a.u_ref - b) a / |a|^2."""
    x = np.array([0.0, 0.0, 0.0, 0.01])
    obs = np.array([[0.0, 0.12, 0.0, -0.005]])
    u_ref = np.array([0.0, 0.005])
    c, _, _ = filters["ssa"].constraints(x, obs)
    a, b = c.safety_A[0], c.safety_b[0]
    expected = u_ref - (a @ u_ref - b) * a / (a @ a)
    r = filters["ssa"](x, obs, u_ref)
    assert r.status == "projected"
    np.testing.assert_allclose(r.u, expected, atol=1e-15)


def test_adapted_ssa_corrects_along_the_clear_direction(filters):
    """Fig. 1a: an obstacle ahead and to the right, crossing the robot's path."""
    x = np.array([0.0, 0.0, 0.0, 0.01])
    obs = np.array([[0.04, 0.1, -0.01, 0.0]])
    u_ref = np.array([0.0, 0.005])
    vanilla = filters["ssa"](x, obs, u_ref)
    adapted = filters["adapted"](x, obs, u_ref)
    assert vanilla.status == adapted.status == "projected"
    away = -obs[0, :2] / np.linalg.norm(obs[0, :2])
    dv = (vanilla.u - u_ref) / np.linalg.norm(vanilla.u - u_ref)
    da = (adapted.u - u_ref) / np.linalg.norm(adapted.u - u_ref)
    assert dv @ away > 0.999  # vanilla: straight back from the obstacle
    w, vecs = np.linalg.eigh(filters["adapted"].metric(x, obs))
    x1 = vecs[:, 0]  # the cheap direction
    assert abs(da @ x1) > 0.75 > 0.1 > abs(dv @ x1)
    assert adapted.u[1] > vanilla.u[1]  # pushed back less: keeps heading to the goal


def test_adapted_metric_follows_the_reference_setup(filters):
    """Q from the reference set-up's closed form, theta and J(theta)."""
    f = filters["adapted"]
    rng = np.random.default_rng(5)
    for _ in range(20):
        x, obs = random_scene(rng, rng.integers(1, 5))
        pts = np.concatenate([obs[:, :2] + j * obs[:, 2:] - x[:2] for j in range(3)])
        px, py = pts[:, 0], pts[:, 1]
        theta = 0.5 * np.arctan2(2 * np.sum(px * py), np.sum(px**2 - py**2))

        def j_of(t, px=px, py=py):
            return np.sum((-np.sin(t) * px + np.cos(t) * py) ** 2)

        t_max, t_min = sorted([theta, theta + np.pi / 2], key=j_of, reverse=True)
        x1 = np.array([np.cos(t_max), np.sin(t_max)])
        x2 = np.array([np.cos(t_min), np.sin(t_min)])
        basis = np.column_stack([x1, x2])
        q = basis @ np.diag([max(j_of(t_min) / j_of(t_max), 1e-3), 1.0]) @ basis.T
        np.testing.assert_allclose(f.metric(x, obs), q, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(f.metric(x, obs)) >= 1e-3 - 1e-15)


def test_adapted_metric_stays_positive_definite_for_collinear_points(filters):
    x = np.zeros(4)
    obs = np.array([[0.1, 0.0, 0.01, 0.0]])  # every forecast point on the x axis
    assert np.linalg.eigvalsh(filters["adapted"].metric(x, obs)).min() == pytest.approx(1e-3)
    np.testing.assert_array_equal(filters["adapted"].metric(x, np.zeros((0, 4))), np.eye(2))


def test_linear_cbf_row_is_the_paper_barrier(filters):
    x = np.array([0.0, 0.0, 0.01, -0.005])
    o = np.array([[0.05, -0.08, -0.01, 0.0]])
    dp, dv = x[:2] - o[0, :2], x[2:] - o[0, 2:]
    s = np.sign(dp)
    h = s @ dp + s @ dv - 0.12
    c, phi, _ = filters["linear_cbf"].constraints(x, o)
    assert phi[0] == pytest.approx(-h)
    # h_dot = s.dv + k s.u >= -gamma h  <=>  -s.u <= s.dv + 0.5 h
    np.testing.assert_allclose(c.safety_A[0], -s)
    assert c.safety_b[0] == pytest.approx(s @ dv + 0.5 * h)


def test_shield_avoids_a_head_on_obstacle(filters):
    x = np.array([0.0, 0.0, 0.0, 0.01])
    obs = np.array([[0.0, 0.13, 0.0, -0.01]])
    r = filters["shield"](x, obs, np.array([0.0, 0.005]))
    assert r.status == "projected" and r.active.all()
    v = x[2:] + r.u
    robot = x[:2] + np.arange(1, 6)[:, None] * v
    obst = obs[0, :2] + np.arange(1, 6)[:, None] * obs[0, 2:]
    assert np.linalg.norm(robot - obst, axis=1).min() >= 0.12
    assert np.all(np.abs(v) <= 0.02 + 1e-15)


@pytest.mark.parametrize(
    "x, obs, u_ref, err, match",
    [
        (np.zeros(3), np.zeros((1, 4)), np.zeros(2), InputShapeError, r"x must have shape \(4,\)"),
        (np.zeros(4), np.ones(4), np.zeros(2), InputShapeError, r"obstacles\[None, :\]"),
        (np.zeros(4), np.ones((1, 4)), np.zeros(3), InputShapeError, "u_ref"),
        (np.r_[0, np.nan, 0, 0], np.ones((1, 4)), np.zeros(2), NonFiniteInputError, r"x .*\[1\]"),
        (np.zeros(4), np.array([[1, 1, np.inf, 0]]), np.zeros(2), NonFiniteInputError, "obstacles"),
        (np.zeros(4), np.ones((1, 4)), np.array([np.nan, 0]), NonFiniteInputError, "u_ref"),
        (np.zeros(4), np.array([[0, 0, 0.01, 0]]), np.zeros(2), UndefinedIndexError, "d = 0"),
    ],
)
@pytest.mark.parametrize("name", QP_FILTERS + ["shield"])
def test_bad_input_gives_a_clear_error(filters, name, x, obs, u_ref, err, match):
    if name == "linear_cbf" and err is UndefinedIndexError:
        r = filters[name](x, obs, u_ref)  # the linear barrier is defined at d = 0
        assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 0.04)
        return
    with pytest.raises(err, match=match):
        filters[name](x, obs, u_ref)


@pytest.mark.parametrize("name", QP_FILTERS + ["shield"])
def test_reference_outside_the_control_set_is_brought_inside(filters, name):
    x = np.array([0.0, 0.0, 0.02, 0.0])  # at the velocity limit in x
    r = filters[name](x, np.zeros((0, 4)), np.array([0.01, 0.0]))
    assert r.status == "projected"
    np.testing.assert_allclose(r.u, [0.0, 0.0], atol=1e-15)


def test_a_reference_a_hair_outside_the_control_set_is_certified(paper_system, obstacle):
    """Found by the notebook's episodes once observations became float32: u_ref leaves
    |v + u| <= 0.02 by 3e-10, the adapted metric is anisotropic (eigenvalue 0.0017), so
    Q (u - u_ref) is itself at the rounding floor and a purely relative stationarity test
    refused the (correct) projection as a SolverError. Both worlds must certify it."""
    from safefilter import ControlAffineSystem, SafetyIndex

    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02, one_step=True)
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)
    adapted = AdaptedSSA(index, eta=0.5, horizon=3)
    x = np.array([-0.06, -0.6612099434535419, -0.02, 0.01740583476178884])
    obs = np.array([[0.06317150858757864, -0.5877755146025022, -0.00787104307528617,
                     -0.01176702076856287]])  # fmt: skip
    u_ref = np.array([0.004, 0.0025941655], dtype=np.float32).astype(float)
    for f in (adapted, adapted.compile(max_obstacles=8)):
        r = f(x, obs, u_ref)
        assert r.status == "projected"
        assert x[3] + r.u[1] <= 0.02 + 1e-15 and np.abs(r.u - u_ref).max() < 1e-9
    rng = np.random.default_rng(5)  # the same at random: references within 1e-16..1e-9 outside
    fast = adapted.compile(max_obstacles=8)
    for _ in range(300):
        x = np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.02, 0.02, 2)]
        obs = np.c_[x[:2] + rng.uniform(-0.3, 0.3, (2, 2)), rng.uniform(-0.015, 0.015, (2, 2))]
        u_ref = rng.uniform(-0.005, 0.005, 2)
        axis = int(rng.integers(2))
        u_ref[axis] = 0.02 - x[2 + axis] + 10 ** rng.uniform(-16, -9)
        if abs(u_ref[axis]) > 0.04:
            continue
        r, rc = adapted(x, obs, u_ref), fast(x, obs, u_ref)
        assert r.status == rc.status
        np.testing.assert_allclose(rc.u, r.u, atol=1e-12)
