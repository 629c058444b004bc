"""The projection QP and the phase one, checked against independent certificates:
HiGHS (scipy.optimize.linprog) for feasibility and the phase-one optimum, and the KKT
conditions (multipliers found by NNLS) for the QP optimum."""

import numpy as np
import pytest
from scipy.optimize import linprog, nnls

from safefilter import Constraints, EmptyControlSetError
from safefilter.qp import min_violation, project, solve_qp


def random_constraints(rng, k, m=2):
    a = rng.normal(size=(k, m))
    b = rng.normal(scale=0.03, size=k) - 0.02 * rng.uniform(size=k)
    v = rng.uniform(-0.02, 0.02, m)
    eye = np.eye(m)
    return Constraints(
        a,
        b,
        np.full(m, -0.04),
        np.full(m, 0.04),
        np.vstack([eye, -eye]),
        np.concatenate([0.02 - v, 0.02 + v]),
    )


def highs_min_violation(c: Constraints) -> float:
    k, m = c.safety_b.size, c.u_min.size
    rows = np.vstack(
        [
            np.hstack([c.safety_A, -np.ones((k, 1))]),
            np.hstack([c.hard_A, np.zeros((c.hard_b.size, 1))]),
        ]
    )
    res = linprog(
        np.r_[np.zeros(m), 1.0],
        A_ub=rows,
        b_ub=np.r_[c.safety_b, c.hard_b],
        bounds=[(None, None)] * (m + 1),
        method="highs",
    )
    assert res.status == 0
    return float(res.fun)


def assert_kkt(q, u_ref, a, b, u, tol=1e-9):
    """u minimises (u-u_ref)^T Q (u-u_ref) over a u <= b: feasible, and the gradient is a
    nonnegative combination of the tight rows."""
    assert np.all(a @ u <= b + tol)
    tight = np.abs(a @ u - b) <= 1e-9
    grad = -2 * q @ (u - u_ref)
    if not np.any(tight):
        np.testing.assert_allclose(grad, 0, atol=tol)
        return
    _, residual = nnls(a[tight].T, grad)
    assert residual <= tol * max(1.0, np.linalg.norm(grad))


@pytest.mark.parametrize("k", [1, 2, 3, 5, 8])
def test_projection_against_highs_and_kkt(k):
    rng = np.random.default_rng(k)
    counts = {"passthrough": 0, "projected": 0, "infeasible": 0}
    for _ in range(300):
        c = random_constraints(rng, k)
        u_ref = rng.uniform(-0.01, 0.01, 2)
        root = rng.normal(size=(2, 2))
        q = root @ root.T + 0.1 * np.eye(2)
        sol = project(q, u_ref, c)
        counts[sol.status] += 1
        t_star = highs_min_violation(c)
        assert c.hard_violation(sol.u) <= 1e-12
        if sol.status == "infeasible":
            assert t_star > 1e-9
            assert sol.slack == pytest.approx(t_star, rel=1e-7, abs=1e-12)
            # the least-violating control attains the phase-one optimum
            assert c.safety_violation(sol.u) == pytest.approx(t_star, rel=1e-7, abs=1e-12)
            # ... and is the closest such control to u_ref
            a = np.vstack([c.safety_A, c.hard_A])
            b = np.r_[c.safety_b + t_star + 1e-11, c.hard_b]
            assert_kkt(q, u_ref, a, b, sol.u, tol=1e-8)
        else:
            assert t_star <= 1e-12
            assert sol.slack == 0.0
            a, b = np.vstack([c.safety_A, c.hard_A]), np.r_[c.safety_b, c.hard_b]
            assert_kkt(q, u_ref, a, b, sol.u)
            if sol.status == "passthrough":
                assert np.array_equal(sol.u, u_ref)
    assert counts["projected"] > 0 and counts["infeasible"] > 0


def test_min_violation_matches_highs_on_many_rows():
    rng = np.random.default_rng(7)
    for _ in range(50):
        c = random_constraints(rng, 12)
        t, u = min_violation(c)
        assert t == pytest.approx(highs_min_violation(c), abs=1e-12)
        assert c.safety_violation(u) == pytest.approx(t, abs=1e-12)


def test_solve_qp_reports_parallel_contradiction():
    a = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert solve_qp(np.eye(2), np.zeros(2), a, np.array([-1.0, -1.0])) is None
    u = solve_qp(np.eye(2), np.zeros(2), a, np.array([-1.0, 2.0]))
    np.testing.assert_allclose(u, [-1.0, 0.0])


def test_empty_control_set_is_an_error():
    eye = np.eye(2)
    c = Constraints(
        np.array([[1.0, 0.0]]),
        np.array([-1.0]),
        -np.ones(2) * 0.04,
        np.ones(2) * 0.04,
        eye,
        np.array([-0.05, 0.0]),
    )
    with pytest.raises(EmptyControlSetError, match="input constraints"):
        project(np.eye(2), np.zeros(2), c)


def test_goldfarb_idnani_certificates_check_and_refuse():
    """An inconsistent pair of rows ends with a Farkas vector that checks; a consistent
    problem with its optimum's KKT multipliers; a tampered certificate fails its check."""
    from safefilter.gi import GIResult, check_farkas, check_kkt, goldfarb_idnani
    from safefilter.qp import solve_qp_steps

    box = np.full(2, 0.04)
    a = np.array([[1.0, 0.0], [-1.0, 0.0], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=float)
    b = np.r_[-0.01, -0.01, 0.04, 0.04, 0.04, 0.04]  # u1 <= -0.01 and u1 >= 0.01
    out = solve_qp_steps(np.eye(2), np.zeros(2), a, b, box)
    assert out.u is None and out.certified and out.steps >= 2
    n, rhs = -a, -b
    res = goldfarb_idnani(np.eye(2), np.zeros(2), n, rhs)
    assert not res.optimal and res.farkas is not None
    assert check_farkas(n, rhs, res.farkas, box)
    assert not check_farkas(n, rhs, np.r_[1.0, 0.0, 0, 0, 0, 0], box)  # one row alone: no proof
    b_ok = np.r_[0.02, 0.01, 0.04, 0.04, 0.04, 0.04]  # -0.01 <= u1 <= 0.02
    res = goldfarb_idnani(np.eye(2), np.array([0.03, 0.0]), n, -b_ok)
    assert res.optimal and np.allclose(res.u, [0.02, 0.0])
    assert check_kkt(np.eye(2), np.array([0.03, 0.0]), n, -b_ok, res)
    wrong = GIResult(True, np.array([0.015, 0.0]), res.active, res.lam, None, res.steps)
    assert not check_kkt(np.eye(2), np.array([0.03, 0.0]), n, -b_ok, wrong)
    negative = GIResult(True, res.u, res.active, -res.lam, None, res.steps)
    assert not check_kkt(np.eye(2), np.array([0.03, 0.0]), n, -b_ok, negative)
