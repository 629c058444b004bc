"""Why no safe control exists: ``filter.conflict(x, obstacles)`` names rows that alone
admit no control, proves it with Farkas multipliers, and the set is irreducible. Each
claim is checked independently: the proof's arithmetic, HiGHS (scipy's linprog) finding
the members infeasible together and feasible with any one dropped, on every infeasible
result of random crowded scenes, compiled and not."""

import shutil
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import linprog

from safefilter import (
    CBF,
    SSA,
    BoundLabel,
    ControlAffineSystem,
    ObstacleModel,
    RowLabel,
    SafetyIndex,
    StateIndex,
)


def crowded(rng, k_max=6):
    """The robot at the origin moving at up to its speed limit, 2 to k_max obstacles
    just outside the collision distance, moving at up to 0.015 per axis."""
    x = np.r_[0.0, 0.0, rng.uniform(-0.02, 0.02, 2)]
    k = int(rng.integers(2, k_max + 1))
    angle, r = rng.uniform(0, 2 * np.pi, k), rng.uniform(0.04, 0.1, k)
    obs = np.c_[r * np.cos(angle), r * np.sin(angle), rng.uniform(-0.015, 0.015, (k, 2))]
    return x, obs


def feasible(a, b):
    res = linprog(np.zeros(a.shape[1]), A_ub=a, b_ub=b, bounds=(None, None), method="highs")
    assert res.status in (0, 2), res.message  # solved, or proved infeasible
    return res.status == 0


def check(conflict, result):
    y, a, b = conflict.multipliers, conflict.A, conflict.b
    assert len(conflict.members) == len(y) == len(b) <= a.shape[1] + 1
    assert np.all(y > 0)
    zero, yb = conflict.proof()
    assert zero <= 1e-12 * (1.0 + np.abs(y) @ np.abs(a).sum(axis=1))
    assert yb < 0 and yb == pytest.approx(-result.slack, rel=1e-6, abs=1e-15)
    assert not feasible(a, b)  # together: no control
    for i in range(len(b)):  # any one dropped: some control
        assert feasible(np.delete(a, i, axis=0), np.delete(b, i))


@pytest.fixture(scope="module")
def paper_filter():
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), d_min=0.12, k=1.0)
    return SSA(index, eta=0.5)


@pytest.mark.parametrize("compiled", [False, True])
def test_every_infeasible_result_has_an_irreducible_proved_conflict(paper_filter, compiled):
    if compiled and shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    filt = paper_filter.compile(max_obstacles=6) if compiled else paper_filter
    rng = np.random.default_rng(7)
    infeasible = 0
    for _ in range(1000):
        x, obs = crowded(rng)
        result = filt(x, obs, np.zeros(2))
        conflict = filt.conflict(x, obs)
        if result.status != "infeasible":
            assert conflict is None
            continue
        infeasible += 1
        check(conflict, result)
        for member in conflict.members:
            if isinstance(member, RowLabel):
                assert member.name == "phi" and 0 <= member.obstacle < len(obs)
                assert result.active[member.obstacle]  # a row the filter imposed
            else:
                assert member.kind in ("u_max", "u_min", "input")
    assert infeasible > 150  # the scenes do crowd the robot


def test_a_state_row_against_the_control_box_is_named():
    """q_dot = u, |u| <= 0.4, and a row that needs u >= 0.5 at q = 0: the conflict is
    that row and u_max, and nothing else."""
    q, u = ca.SX.sym("q", 1), ca.SX.sym("u", 1)
    system = ControlAffineSystem.from_dynamics(q, u, x_dot=u, u_min=-0.4, u_max=0.4)
    index = StateIndex(system, [0.5 - q[0]], name="floor")  # phi = 0.5 - q <= 0 safe
    cbf = CBF([index], gamma=1.0)  # q_dot >= gamma (0.5 - q): u >= 0.5 at q = 0
    result = cbf(np.zeros(1), None, np.zeros(1))
    assert result.status == "infeasible"
    conflict = cbf.conflict(np.zeros(1), None)
    assert conflict.members == (RowLabel("floor", 0, 0, None), BoundLabel("u_max", 0))
    check(conflict, result)
    assert str(conflict) == "no control meets these together: floor row 0; u_max[0]"
    assert cbf.conflict(np.array([0.2]), None) is None  # u = 0.3 is safe there


def _same(got, want):
    assert got.members == want.members
    np.testing.assert_allclose(got.multipliers, want.multipliers, rtol=1e-9)
    np.testing.assert_allclose(got.b, want.b, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got.A, want.A, rtol=1e-12, atol=1e-15)


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_the_result_carries_its_conflict_in_every_path(paper_filter):
    """result.conflict: the Python filter's, the compiled call's (the CPython extension's
    and ctypes'), and a batch's (obstacles named by their slots), the same rows."""
    compiled = paper_filter.compile(max_obstacles=6)
    rng = np.random.default_rng(11)
    scenes = [crowded(rng) for _ in range(300)]
    obstacles = np.zeros((len(scenes), 6, 4))
    mask = np.zeros((len(scenes), 6))
    for i, (_, obs) in enumerate(scenes):
        obstacles[i, : len(obs)], mask[i, : len(obs)] = obs, 1
    xs = np.array([x for x, _ in scenes])
    batch = compiled.batch(xs, obstacles, mask, np.zeros((len(scenes), 2)))
    infeasible = 0
    for i, (x, obs) in enumerate(scenes):
        want = paper_filter.conflict(x, obs)
        results = (paper_filter(x, obs, np.zeros(2)), compiled(x, obs, np.zeros(2)),
                   compiled._call_ctypes(x, obs, np.zeros(2)))  # fmt: skip
        for result in results:
            assert (result.conflict is None) == (want is None) == (result.status != "infeasible")
            if want is not None:
                _same(result.conflict, want)
                check(result.conflict, result)
        if want is None:
            assert batch.conflict(i) is None
            continue
        infeasible += 1
        _same(batch.conflict(i), want)  # the first k slots hold obstacles 0..k-1
    assert infeasible > 40


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_the_compiled_conflict_names_the_control_box():
    q, u = ca.SX.sym("q", 1), ca.SX.sym("u", 1)
    system = ControlAffineSystem.from_dynamics(q, u, x_dot=u, u_min=-0.4, u_max=0.4)
    cbf = CBF([StateIndex(system, [0.5 - q[0]], name="floor")], gamma=1.0).compile()
    result = cbf(np.zeros(1), None, np.zeros(1))
    assert result.conflict.members == (RowLabel("floor", 0, 0, None), BoundLabel("u_max", 0))
    assert cbf(np.array([0.2]), None, np.zeros(1)).conflict is None


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_ten_thousand_scenes_every_conflict_minimal_and_proved(paper_filter):
    """Every infeasible result of 10,000 random crowded scenes (batched, compiled): its
    conflict is proved (Farkas, checked) and minimal (HiGHS: infeasible together,
    feasible with any one member dropped)."""
    compiled = paper_filter.compile(max_obstacles=6)
    rng = np.random.default_rng(2026)
    n = 10_000
    xs, obstacles, mask = np.zeros((n, 4)), np.zeros((n, 6, 4)), np.zeros((n, 6))
    for i in range(n):
        xs[i], obs = crowded(rng)
        obstacles[i, : len(obs)], mask[i, : len(obs)] = obs, 1
    batch = compiled.batch(xs, obstacles, mask, np.zeros((n, 2)))
    bad = np.flatnonzero(batch.status_code == 2)
    assert len(bad) > 1000
    for i in bad:
        conflict = batch.conflict(int(i))
        check(conflict, SimpleNamespace(slack=batch.slack[i]))  # check reads the slack
