"""The filters' laws (verify/laws.py) as hypothesis properties, for every filter,
uncompiled and compiled. Profile: HYPOTHESIS_PROFILE=fast (default) or ci."""

import shutil

import casadi as ca
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import verify.strategies as vs
from safefilter import (
    CBF,
    SSA,
    AdaptedSSA,
    ControlAffineSystem,
    FilterResult,
    LinearCBF,
    ObstacleModel,
    ProbabilisticShield,
    SafetyIndex,
)
from verify.certify import certify
from verify.laws import check_laws, rollout, silent_collisions

HAS_CC = shutil.which("cc") is not None
FILTERS = ["ssa", "adapted", "cbf", "linear_cbf"]


@pytest.fixture(scope="module")
def built(paper_system, obstacle, paper_index, tmp_path_factory):
    filters = {
        "ssa": SSA(paper_index, eta=0.5),
        "adapted": AdaptedSSA(paper_index, eta=0.5),
        "cbf": CBF(paper_index, gamma=0.5),
        "linear_cbf": LinearCBF(paper_system, obstacle),
    }
    cache = tmp_path_factory.mktemp("laws_cache")
    compiled = (
        {k: f.compile(max_obstacles=5, cache_dir=cache) for k, f in filters.items()}
        if HAS_CC
        else {}
    )
    return filters, compiled


@pytest.mark.parametrize(
    "compiled",
    [False, pytest.param(True, marks=pytest.mark.skipif(not HAS_CC, reason="needs a C compiler"))],
)
@pytest.mark.parametrize("name", FILTERS)
@given(scene=vs.scenes(max_obstacles=5))
def test_laws_1_to_4(built, name, compiled, scene):
    x, obs, u_ref = scene
    filt = built[0][name]
    run = built[1][name] if compiled else filt
    result = run(x, obs, u_ref)
    again = run(x, obs, u_ref)  # and a call is a function of its arguments
    assert np.array_equal(again.u, result.u) and again.status == result.status
    c, phi, active = filt.constraints(x, obs)
    np.testing.assert_array_equal(result.active, active)
    check_laws(filt.metric(x, obs), u_ref, c, result)


@given(scene=vs.scenes(max_obstacles=5))
def test_shield_stays_in_the_control_set_and_passes_through(paper_index, scene):
    x, obs, u_ref = scene
    shield = ProbabilisticShield(paper_index)
    r = shield(x, obs, u_ref)
    c, phi, active = shield.constraints(x, obs)
    assert c.hard_violation(r.u) <= 1e-12
    if not active.any() and c.hard_violation(u_ref) <= 0:
        assert r.status == "passthrough" and np.array_equal(r.u, u_ref)


# -- 5. forward invariance under a certified index ---------------------------------------
U_MAX, REL_V, D_HIGH = 0.1, 0.05, 0.3


@pytest.fixture(scope="module")
def certified():
    """The paper's index with |u| <= 0.1 and no velocity bound, proved valid for relative
    speeds up to 0.05 per axis and 0.03 <= d <= 0.3 (every phi >= 0 state at such speeds)."""
    system = ControlAffineSystem.double_integrator(2, u_max=U_MAX, v_max=None)
    obstacle = ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)
    x, o = system.state, obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    cert = certify(
        index,
        ([0, 0, -REL_V, -REL_V], [0, 0, REL_V, REL_V]),
        ([-D_HIGH, -D_HIGH, 0, 0], [D_HIGH, D_HIGH, 0, 0]),
        0.5,
        where=[d - 0.03, D_HIGH - d],
        max_boxes=5_000_000,
    )
    assert cert.status == "proved"
    filt = SSA(index, eta=0.5)
    fast = filt.compile(max_obstacles=4) if HAS_CC else filt
    phi = ca.Function("phi", [x, o], [index.phi])
    return fast, phi


DT = 0.02
D_TOL = np.sqrt(2) * REL_V * DT
"""The law holds in continuous time; the rollout holds each control for DT (zero-order
hold), so between two filter calls robot and obstacle can close by up to |v_rel| DT
before the next call reacts: the distance may dip that far below d_min (the dip tends
to 0 with DT; the first example below dips 1.0e-4)."""


def _law_5(certified, x0, obs0, v_goal):
    fast, phi = certified

    def policy(x):  # track a velocity, within the policy's authority
        return np.clip(0.5 * (v_goal - x[2:]), -0.005, 0.005)

    run = rollout(fast, phi, x0, obs0, policy, duration=30.0, dt=DT)
    rel_v = run.robot[:, 2:] - obs0[0, 2:]
    assert np.abs(rel_v).max() <= REL_V, "left the certified region; widen the certificate"
    assert "infeasible" not in run.status
    assert run.phi.max() <= 2e-4, f"phi reached {run.phi.max():.3g}"
    assert run.distance.min() >= 0.12 - D_TOL, f"d fell to {run.distance.min():.4f}"
    return run


def test_law_5_zero_order_hold_example(certified):
    """Found by the ci profile: d dips to 0.11990 (1.0e-4 below d_min) at DT = 0.02, and
    the dip shrinks with DT: a discretisation effect, not a certificate failure."""
    x0 = np.array([0.0, 0.0, -0.0078125, 0.0])
    obs0 = np.array([[-0.01083541, 0.12648988, 0.0, 0.0]])
    run = _law_5(certified, x0, obs0, np.array([0.0, 0.01]))
    assert 0.12 - D_TOL < run.distance.min() < 0.12


@given(start=st.data())
def test_law_5_forward_invariance(certified, start):
    _, phi = certified
    x0, obs0 = start.draw(vs.safe_starts(phi, d_min=0.12, n_obstacles=1))
    v_goal = np.array(start.draw(st.sampled_from([(0.0, 0.0), (0.0, 0.01), (0.01, -0.01)])))
    _law_5(certified, x0, obs0, v_goal)


# -- 6. no silent collision -----------------------------------------------------------
LAW6_DT, LAW6_WINDOW = 0.25, 60
"""Law 6's clock: a filter call every 0.25 time units; a report of "infeasible" with the
obstacle concerned excuses distances below d_min for the next 60 calls (15 time units,
time to leave the obstacle's d_min disc at the speeds below; the longest gap seen for the
real filter is 45 calls)."""


def converging_scenes(n, seed=0):
    """Four obstacles converging on the robot from 0.2-0.4 away at 0.01-0.03 per time unit,
    faster than the robot may move (0.02): collisions happen without a filter."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        ang, dist = rng.uniform(0, 2 * np.pi, 4), rng.uniform(0.2, 0.4, 4)
        speed, head = rng.uniform(0.01, 0.03, 4), ang + np.pi + rng.uniform(-0.3, 0.3, 4)
        obs = np.c_[
            dist * np.cos(ang), dist * np.sin(ang), speed * np.cos(head), speed * np.sin(head)
        ]
        yield np.array([0.0, 0.0, *rng.uniform(-0.01, 0.01, 2)]), obs


def law_6(filt, index, n=30):
    phi = ca.Function("phi", [index.system.state, index.obstacle.state], [index.phi])
    checks = violations = 0
    for x0, obs0 in converging_scenes(n):
        run = rollout(filt, phi, x0, obs0, np.zeros(2), duration=40.0, dt=LAW6_DT)
        c, v = silent_collisions(run, 0.12, LAW6_WINDOW)
        checks, violations = checks + c, violations + v
    return checks, violations


def _ssa(paper_system, obstacle, eta=0.5, robot_only=False):
    index = SafetyIndex.distance(paper_system, obstacle, 0.12, 1.0, robot_only=robot_only)
    filt = SSA(index, eta=eta)
    return (filt.compile(max_obstacles=4) if HAS_CC else filt), index


class NoFilter:
    """A mutant: passes u_ref through and never reports anything."""

    def __init__(self, filt):
        self.filt = filt

    def __call__(self, x, obs, u_ref):
        r = self.filt(x, obs, u_ref)
        return FilterResult(np.asarray(u_ref, float), "passthrough", 0.0, r.phi.copy(),
                            np.zeros(len(obs), bool), 0.0)  # fmt: skip


def test_law_6_no_silent_collision(paper_system, obstacle):
    filt, index = _ssa(paper_system, obstacle)
    checks, violations = law_6(filt, index)
    assert checks >= 500, f"the law was checked only {checks} times: the scenes are too easy"
    assert violations == 0, f"{violations} of {checks} steps inside d_min were not excused"


@pytest.mark.parametrize("mutant", ["no filter", "robot-only index", "eta 0.01"])
def test_mutants_fail_law_6(paper_system, obstacle, mutant):
    """The law has teeth: each broken filter lets the robot inside d_min unannounced."""
    if mutant == "no filter":
        filt, index = _ssa(paper_system, obstacle)
        filt = NoFilter(filt)
    elif mutant == "robot-only index":
        filt, index = _ssa(paper_system, obstacle, robot_only=True)
    else:
        filt, index = _ssa(paper_system, obstacle, eta=0.01)
    checks, violations = law_6(filt, index)
    assert violations > 0, f"{mutant}: law 6 held ({checks} checks); it cannot tell this mutant"
