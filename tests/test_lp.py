"""The phase-one LP by the active-set method: HiGHS's optimum, a bounded number of steps,
and a certificate that refuses to report what it cannot check."""

import itertools

import numpy as np
import pytest
from scipy.optimize import linprog

import safefilter.qp as qp
from safefilter import CBF, ControlAffineSystem, ObstacleModel, SafetyIndex
from safefilter.errors import SolverError
from safefilter.lp import active_set_lp
from safefilter.qp import Constraints, min_violation


def problem(rng, m, k, kind="random"):
    """Safety rows S u <= s, the box |u| <= 0.04 and |v + u| <= 0.02, as the filters build."""
    s_a = rng.normal(size=(k, m))
    s_b = rng.normal(size=k) * 0.05
    if kind == "duplicated":
        s_a[1], s_b[1] = s_a[0], s_b[0]
        s_a[3], s_b[3] = s_a[2], s_b[2]
    elif kind == "parallel":
        s_a[1], s_b[1] = 3.0 * s_a[0], 3.0 * s_b[0] + 1e-3
        s_a[2], s_b[2] = -s_a[0], -s_b[0] + 1e-4
    elif kind == "through a vertex":  # every row passes through the box corner (0.04, ...)
        s_b = s_a @ np.full(m, 0.04)
    elif kind == "t* = 0":  # rows meet exactly at the origin, which is feasible
        s_b = np.zeros(k)
    v = rng.uniform(-0.02, 0.02, m)
    return Constraints(
        safety_A=s_a, safety_b=s_b, u_min=np.full(m, -0.04), u_max=np.full(m, 0.04),
        input_A=np.vstack([np.eye(m), -np.eye(m)]), input_b=np.r_[0.02 - v, 0.02 + v],
    )  # fmt: skip


def highs(c):
    m, k = c.hard_A.shape[1], c.safety_b.size
    a = np.block([[c.safety_A, -np.ones((k, 1))], [c.hard_A, np.zeros((c.hard_b.size, 1))]])
    res = linprog(np.r_[np.zeros(m), 1.0], A_ub=a, b_ub=np.r_[c.safety_b, c.hard_b],
                  bounds=[(None, None)] * (m + 1), method="highs")  # fmt: skip
    assert res.status == 0
    return res.fun


KINDS = ["random", "duplicated", "parallel", "through a vertex", "t* = 0"]


@pytest.mark.parametrize("m", [2, 3, 4, 6])
def test_agrees_with_highs_on_random_and_degenerate_problems(m):
    rng = np.random.default_rng(m)
    for trial in range(250):
        k = int(rng.choice([4, 8, 16, 32, 64]))
        c = problem(rng, m, k, KINDS[trial % len(KINDS)])
        t_star, u_star = min_violation(c)
        want = highs(c)
        assert t_star == pytest.approx(want, rel=1e-9, abs=1e-12), (m, k, KINDS[trial % 5])
        assert np.max(c.safety_A @ u_star - c.safety_b) <= t_star + 1e-12
        assert np.all(c.hard_A @ u_star <= c.hard_b + 1e-12)


def enumerated_min_violation(c):
    """An independent reference: the best feasible vertex of the LP in (u, t), every
    vertex tried (cheap for few rows)."""
    m, k = c.hard_A.shape[1], c.safety_b.size
    rows = np.vstack([np.hstack([c.safety_A, -np.ones((k, 1))]),
                      np.hstack([c.hard_A, np.zeros((c.hard_b.size, 1))])])  # fmt: skip
    rhs = np.r_[c.safety_b, c.hard_b]
    best = np.inf
    for subset in itertools.combinations(range(len(rhs)), m + 1):
        mat = rows[list(subset)]
        if subset[0] >= k or abs(np.linalg.det(mat)) <= 1e-12:
            continue
        z = np.linalg.solve(mat, rhs[list(subset)])
        if np.all(rows @ z <= rhs + 1e-10):
            best = min(best, z[-1])
    return best


@pytest.mark.slow
def test_agrees_with_vertex_enumeration_where_that_is_cheap():
    rng = np.random.default_rng(7)
    for trial in range(300):
        m, k = int(rng.choice([2, 3])), int(rng.choice([4, 6]))
        c = problem(rng, m, k, KINDS[trial % len(KINDS)])
        walked, _ = min_violation(c)
        assert walked == pytest.approx(enumerated_min_violation(c), rel=1e-9, abs=1e-12)


def scaled_rows(c):
    """The phase one's rows in (u, t), scaled to unit norm, and a feasible start."""
    m, k = c.hard_A.shape[1], c.safety_b.size
    rows = np.vstack([np.hstack([c.safety_A, -np.ones((k, 1))]),
                      np.hstack([c.hard_A, np.zeros((c.hard_b.size, 1))])])  # fmt: skip
    norms = np.linalg.norm(rows, axis=1)
    u0 = qp.solve_qp(np.eye(m), np.zeros(m), c.hard_A, c.hard_b)
    t0 = float(np.max(c.safety_A @ u0 - c.safety_b)) + 1e-9
    return rows / norms[:, None], np.r_[c.safety_b, c.hard_b] / norms, np.r_[u0, t0]


def test_six_controls_and_64_obstacles_take_a_bounded_number_of_steps():
    """Counted steps, not seconds: at most 3 (m + 1) on every scene (16 seen at m = 6)."""
    rng = np.random.default_rng(3)
    most = 0
    for _ in range(300):
        c = problem(rng, 6, 64)
        rows, rhs, z0 = scaled_rows(c)
        res = active_set_lp(rows, rhs, np.r_[np.zeros(6), 1.0], z0)
        most = max(most, res.steps)
        assert res.z[-1] == pytest.approx(highs(c), rel=1e-9, abs=1e-12)
    assert most <= 3 * (6 + 1)


def test_an_unchecked_answer_is_never_reported():
    c = problem(np.random.default_rng(0), 3, 16)
    rows, rhs, z0 = scaled_rows(c)
    objective = np.r_[np.zeros(3), 1.0]
    with pytest.raises(SolverError, match="start point violates"):
        active_set_lp(rows, rhs, objective, np.r_[z0[:3], z0[3] - 1.0])
    with pytest.raises(SolverError, match="no optimum after 1 steps"):
        active_set_lp(rows, rhs, objective, z0, max_steps=1)
    with pytest.raises(SolverError, match="unbounded"):  # no safety rows: t is free below
        active_set_lp(rows[16:], rhs[16:], objective, z0)


def test_the_uncompiled_filter_decides_four_controls_among_32_obstacles():
    """The case that took seconds by enumeration: the same verdict as HiGHS."""
    system = ControlAffineSystem.double_integrator(4, u_max=0.04, v_max=0.02)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(4), 0.12, 1.0)
    filt = CBF(index, gamma=0.5)
    rng = np.random.default_rng(5)
    statuses = set()
    for _ in range(40):
        x = np.r_[np.zeros(4), rng.uniform(-0.02, 0.02, 4)]
        direction = rng.normal(size=(32, 4))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        obs = np.c_[direction * rng.uniform(0.1, 0.3, (32, 1)), rng.uniform(-0.015, 0.015, (32, 4))]
        res = filt(x, obs, rng.uniform(-0.04, 0.04, 4))
        c = filt.constraints(x, obs)[0]
        t_star = highs(c)
        assert (res.status == "infeasible") == (t_star > 1e-12 * (1 + abs(t_star)))
        if res.status == "infeasible":
            assert res.slack == pytest.approx(t_star, rel=1e-9)
        statuses.add(res.status)
    assert {"infeasible", "projected"} <= statuses
