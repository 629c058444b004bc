"""The polynomial solvers against independent ones, at 2, 3, 4 and 6 controls and up to
64 obstacles, uncompiled and compiled: HiGHS decides the phase one (the infeasible
verdict and t*) and qpOASES the projection (u), on random scenes and on degenerate ones
(duplicated obstacles, obstacles on one ray, so parallel rows, opposite obstacles, so
antiparallel rows, rows through a vertex of the box, t* = 0 exactly). The hypothesis laws
of verify run on the same sizes, and the solver steps are counted."""

import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import verify.strategies as vs
from safefilter import CBF, ControlAffineSystem, ObstacleModel, SafetyIndex
from safefilter.qp import Constraints, project
from verify.laws import BORDER, check_laws, independent_min_violation, independent_projection

HAS_CC = shutil.which("cc") is not None
CONTROLS = [2, 3, 4, 6]
KINDS = ["random", "duplicated", "one ray", "opposite", "resting"]
U_MAX = 0.04


def make_filter(m):
    system = ControlAffineSystem.double_integrator(m, u_max=U_MAX, v_max=0.02)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(m), 0.12, 1.0)
    return CBF(index, gamma=0.5)


@pytest.fixture(scope="module")
def filters(tmp_path_factory):
    cache = tmp_path_factory.mktemp("agreement_cache")
    out = {}
    for m in CONTROLS:
        filt = make_filter(m)
        out[m] = (filt, filt.compile(max_obstacles=64, cache_dir=cache) if HAS_CC else None)
    return out


def scene(rng, m, k, kind):
    """A robot state, k obstacles around it and a reference control, of the given kind."""
    x = np.r_[rng.uniform(-0.5, 0.5, m), rng.uniform(-0.02, 0.02, m)]
    ray = rng.normal(size=(k, m))
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    dist = rng.uniform(0.1, 0.3, (k, 1))
    vel = rng.uniform(-0.015, 0.015, (k, m))
    if kind == "duplicated":  # every obstacle twice: identical rows
        half = (k + 1) // 2
        ray, dist, vel = (np.r_[a[:half], a[:half]][:k] for a in (ray, dist, vel))
    elif kind == "one ray":  # all in one direction, same velocity: parallel rows
        ray[:] = ray[0]
        vel[:] = vel[0]
    elif kind == "opposite":  # pairs on opposite sides: antiparallel rows
        ray[1::2] = -ray[0::2][: ray[1::2].shape[0]]
    elif kind == "resting":  # nothing moves: rows through the origin's neighbourhood
        x[m:] = 0.0
        vel[:] = 0.0
    obs = np.c_[x[:m] + ray * dist, vel]
    return x, obs, rng.uniform(-U_MAX, U_MAX, m)


def agree(c: Constraints, u_ref, res) -> None:
    """The result against HiGHS's t* and qpOASES's projection (laws 1-4 and the point)."""
    check_laws(np.eye(u_ref.size), u_ref, c, res)
    if res.status == "projected":  # Q = I: the projection is unique, compare the points
        best = independent_projection(np.eye(u_ref.size), u_ref, c)
        assert np.max(np.abs(res.u - best)) <= 1e-7, (res.u, best)
    elif res.status == "infeasible":  # the closest of the least-violating controls
        best = independent_projection(np.eye(u_ref.size), u_ref, c, relax=res.slack + 1e-12)
        if c.safety_violation(best) <= res.slack + 1e-10 and c.hard_violation(best) <= 1e-10:
            cost, cost_best = ((v - u_ref) @ (v - u_ref) for v in (res.u, best))
            assert cost <= cost_best * (1 + 1e-6) + 1e-14, (res.u, best)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("m", CONTROLS)
@pytest.mark.slow
def test_agrees_with_highs_and_qpoases_on_random_and_degenerate_scenes(filters, m, compiled):
    if compiled and not HAS_CC:
        pytest.skip("needs a C compiler")
    filt, fast = filters[m]
    run = fast if compiled else filt
    rng = np.random.default_rng(100 + m)
    statuses = set()
    n = 500 if compiled else 120
    for trial in range(n):
        k = int(rng.choice([1, 4, 8, 16, 32, 64]))
        kind = KINDS[trial % len(KINDS)]
        x, obs, u_ref = scene(rng, m, k, kind)
        res = run(x, obs, u_ref)
        c = filt.constraints(x, obs)[0]
        try:
            agree(c, u_ref, res)
        except AssertionError as exc:
            raise AssertionError(f"m={m} k={k} {kind} trial {trial}: {exc}") from None
        statuses.add(res.status)
    assert {"projected", "infeasible"} <= statuses


@pytest.mark.slow
def test_compiled_and_uncompiled_give_the_same_answers(filters):
    if not HAS_CC:
        pytest.skip("needs a C compiler")
    rng = np.random.default_rng(11)
    for m in CONTROLS:
        filt, fast = filters[m]
        for trial in range(60):
            x, obs, u_ref = scene(rng, m, int(rng.choice([4, 16, 64])), KINDS[trial % 5])
            a, b = filt(x, obs, u_ref), fast(x, obs, u_ref)
            assert a.status == b.status
            assert np.max(np.abs(a.u - b.u)) <= 1e-12 and abs(a.slack - b.slack) <= 1e-12


def rows_problem(rng, m, k, kind):
    """Safety rows S u <= s on the box |u| <= 0.04 and |v + u| <= 0.02 (as tests/test_lp.py)."""
    s_a = rng.normal(size=(k, m))
    s_b = rng.normal(size=k) * 0.05
    if kind == "through a vertex":  # every row through the box corner (0.04, ...)
        s_b = s_a @ np.full(m, U_MAX)
    elif kind == "t* = 0":  # rows in opposite pairs through the origin: t* = 0 exactly
        s_a[1::2] = -s_a[0::2][: s_a[1::2].shape[0]]
        s_b = np.zeros(k)
    v = rng.uniform(-0.02, 0.02, m)
    return Constraints(
        safety_A=s_a, safety_b=s_b, u_min=np.full(m, -U_MAX), u_max=np.full(m, U_MAX),
        input_A=np.vstack([np.eye(m), -np.eye(m)]), input_b=np.r_[0.02 - v, 0.02 + v],
    )  # fmt: skip


@pytest.mark.parametrize("kind", ["through a vertex", "t* = 0"])
@pytest.mark.parametrize("m", CONTROLS)
def test_rows_through_a_vertex_and_an_exact_zero_phase_one(m, kind):
    rng = np.random.default_rng(m)
    for _ in range(40):
        k = int(rng.choice([4, 16, 64]))
        c = rows_problem(rng, m, k, kind)
        u_ref = rng.uniform(-U_MAX, U_MAX, m)
        res = project(np.eye(m), u_ref, c)
        t_star = independent_min_violation(c)
        if kind == "t* = 0":
            assert abs(t_star) <= 1e-12 and res.status != "infeasible"
        if res.status == "infeasible":
            assert t_star > -BORDER and res.slack == pytest.approx(t_star, rel=1e-9, abs=1e-12)
        else:
            assert t_star <= BORDER and c.safety_violation(res.u) <= 1e-10
            best = independent_projection(np.eye(m), u_ref, c)
            assert np.max(np.abs(res.u - best)) <= 1e-7


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("m", CONTROLS)
@settings(max_examples=15)
@given(data=st.data())
@pytest.mark.slow
def test_laws_at_every_size(filters, m, compiled, data):
    if compiled and not HAS_CC:
        pytest.skip("needs a C compiler")
    x, obs, u_ref = data.draw(vs.crowds(m, 64))
    filt, fast = filters[m]
    res = (fast if compiled else filt)(x, obs, u_ref)
    check_laws(np.eye(m), u_ref, filt.constraints(x, obs)[0], res)


MAX_STEPS = 60
"""The most solver steps (Goldfarb-Idnani's and the LP's, added up) a call may take at 6
controls and 64 obstacles; 32 is the most seen here over 2,000 random scenes."""


@pytest.mark.slow
def test_six_controls_and_64_obstacles_take_a_bounded_number_of_steps(filters):
    """Counted steps, not seconds, compiled (batch reports them) and uncompiled."""
    filt, fast = filters[6]
    rng = np.random.default_rng(6)
    problems = [scene(rng, 6, 64, KINDS[i % 5]) for i in range(1000)]
    most = 0
    for x, obs, u_ref in problems[:150]:
        c = filt.constraints(x, obs)[0]
        most = max(most, project(np.eye(6), u_ref, c).steps)
    assert 0 < most <= MAX_STEPS
    if fast is None:
        return
    xs, os_, us = (np.array([p[i] for p in problems]) for i in range(3))
    batch = fast.batch(xs, os_, np.ones((len(problems), 64)), us)
    assert (batch.status_code == 2).any() and (batch.status_code == 1).any()
    assert 0 < batch.steps.max() <= MAX_STEPS, batch.steps.max()
