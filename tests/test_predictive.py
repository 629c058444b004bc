"""The predictive filter: a plan it reports holds when replayed independently (the
one-step filter, called on every predicted state, has a safe control there, and every
obstacle keeps its distance); the compiled single and batched calls decide as the
CasADi reference does; and in the clustered environment it leaves the one-step filter
without a safe control far less often than the one-step filter alone."""

import pickle

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from envs import goal_seeking_policy
from envs.wrappers import SafetyFilterWrapper
from safefilter import (
    CBF,
    SSA,
    Backup,
    ConfigurationError,
    ControlAffineSystem,
    ObstacleModel,
    PredictiveFilter,
    SafetyIndex,
    StateIndex,
)
from safefilter.predictive import PLANS

KEEP, ACCEL = 0.03, 5.7e-5


def robot():
    return ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02, one_step=True)


def predictive(kind="ssa", terminal="feasible", state_index=False, horizon=10):
    system, obstacle = robot(), ObstacleModel.constant_velocity(2)
    indices = [SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)]
    if state_index:  # keep y above -0.5
        indices.append(StateIndex(system, -0.5 - system.state[1] - system.state[3]))
    one = SSA(indices, eta=0.5) if kind == "ssa" else CBF(indices, gamma=0.5)
    return PredictiveFilter(
        one, horizon=horizon, keep_distance=KEEP, obstacle_acceleration=ACCEL, terminal=terminal
    )


def scene(rng, k_max=8):
    x = np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.02, 0.02, 2)]
    k = int(rng.integers(0, k_max + 1))
    o = np.c_[x[:2] + rng.uniform(-0.25, 0.25, (k, 2)), rng.uniform(-0.015, 0.015, (k, 2))]
    return x, o, rng.uniform(-0.005, 0.005, 2)


def replay(pf, x, o, result):
    """Step the robot by the plan (its first control, then its backup's, clipped) and the
    obstacles at constant velocity; at each of the N states check the distances and that
    the uncompiled one-step filter has a safe control there."""
    j = [b.name for b in pf.backups].index(result.backup)
    slots = max(len(o), 1)
    _, laws = pf.plan_functions(slots)
    u, o = np.array(result.u), o.copy()
    for k in range(1, pf.horizon + 1):
        x = np.r_[x[:2] + x[2:] + u, x[2:] + u]
        o[:, :2] += o[:, 2:]
        d = np.linalg.norm(x[:2] - o[:, :2], axis=1)
        assert np.all(d >= KEEP + 0.5 * ACCEL * k**2 - 1e-12), (k, d)
        assert pf.one_step(x, o, np.zeros(2)).status != "infeasible", k
        padded, mask = np.zeros((slots, 4)), np.zeros(slots)
        padded[: len(o)], mask[: len(o)] = o, 1.0
        u = np.asarray(laws(x, padded.T, mask), dtype=float)[:, j]


def test_a_reported_plan_holds_when_replayed():
    pf, rng = predictive(), np.random.default_rng(1)
    seen = dict.fromkeys(PLANS, 0)
    for _ in range(60):
        x, o, u_ref = scene(rng)
        res = pf(x, o, u_ref)
        seen[res.plan] += 1
        assert res.status == {"kept": "passthrough", "none": "infeasible"}.get(
            res.plan, "projected"
        )
        if res.plan == "kept":
            assert np.array_equal(res.u, u_ref)
        if res.plan != "none":
            assert res.margin >= 0
            replay(pf, x, o, res)
    assert seen["kept"] and seen["modified"]


@pytest.mark.parametrize(
    "kind, terminal, state_index", [("ssa", "feasible", False), ("cbf", "clear", True)]
)
def test_compiled_single_and_batch_decide_as_the_reference(kind, terminal, state_index, tmp_path):
    pf = predictive(kind, terminal, state_index, horizon=6)
    cp = pf.compile(8, cache_dir=tmp_path)
    rng = np.random.default_rng(2)
    problems = [scene(rng) for _ in range(80)]
    xs = np.array([p[0] for p in problems])
    obs, mask = np.zeros((80, 8, 4)), np.zeros((80, 8))
    for i, (_, o, _) in enumerate(problems):
        obs[i, : len(o)], mask[i, : len(o)] = o, 1
    batch = cp.batch(xs, obs, mask, np.array([p[2] for p in problems]))
    plans = set()
    for i, (x, o, u_ref) in enumerate(problems):
        ref, got = pf(x, o, u_ref), cp(x, o, u_ref)
        plans.add(ref.plan)
        assert (got.plan, got.backup, got.status) == (ref.plan, ref.backup, ref.status)
        np.testing.assert_allclose(got.u, ref.u, atol=1e-12)
        np.testing.assert_allclose(got.margin, ref.margin, rtol=1e-9, atol=1e-12)
        assert got.binding == ref.binding and got.one_step_status == ref.one_step_status
        assert PLANS[batch.plan_code[i]] == ref.plan and batch.status[i] == ref.status
        np.testing.assert_allclose(batch.u[i], ref.u, atol=1e-12)
    assert {"kept", "modified"} <= plans


def test_the_plan_looks_past_the_step():
    """Four obstacles around the robot, none of them close enough for the one-step
    filter to act: it passes u_ref through; no plan from u_ref holds, so the predictive
    filter turns away now."""
    pf = predictive()
    x = np.array([0.0, 0.0, 0.009, 0.0115])
    o = np.array(
        [
            [0.203, -0.082, 0.009, -0.006],
            [-0.206, -0.075, 0.001, 0.009],
            [-0.154, 0.111, 0.011, -0.008],
            [0.182, -0.046, -0.011, 0.012],
        ]
    )
    u_ref = np.array([-0.0026, 0.004])
    res = pf(x, o, u_ref)
    assert pf.one_step(x, o, u_ref).status == "passthrough"
    assert (res.plan, res.one_step_status) == ("backup", "passthrough")
    assert res.status == "projected" and not np.array_equal(res.u, u_ref)
    replay(pf, x, o, res)
    for backup in range(len(pf.backups)):  # and indeed no plan from u_ref holds
        plans, _ = pf.plan_functions(len(o))
        assert np.asarray(plans[backup](x, o.T, np.ones(len(o)), u_ref)).min() < 0


def test_in_the_environment_the_one_step_filter_keeps_a_safe_control():
    """Twenty episodes of the goal-seeking policy, sensing 0.3: the predictive filter
    leaves the one-step filter without a safe control in far fewer episodes, and never
    collides."""

    def episodes(filt):
        infeasible = collisions = 0
        for seed in range(20):
            env = SafetyFilterWrapper(
                gym.make("ClusteredDynamic-v0", max_episode_steps=400, sensing_range=0.3), filt
            )
            obs, info = env.reset(seed=seed)
            hit = False
            for _ in range(400):
                obs, _, term, trunc, info = env.step(goal_seeking_policy(obs))
                hit |= info["one_step_status"] == "infeasible"
                if term or trunc:
                    break
            infeasible += hit
            collisions += info["collision"]
        return infeasible, collisions

    pf = predictive().compile(8)
    one_step = pf.one_step
    base, _ = episodes(one_step)
    ahead, hits = episodes(pf)
    assert hits == 0
    assert base >= 4 and ahead <= base // 4, (base, ahead)


def test_clear_errors():
    system, obstacle = robot(), ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)
    with pytest.raises(ConfigurationError, match="horizon"):
        PredictiveFilter(SSA(index), horizon=0)
    with pytest.raises(ConfigurationError, match="terminal"):
        PredictiveFilter(SSA(index), terminal="forever")
    with pytest.raises(ConfigurationError, match="uncompiled"):
        PredictiveFilter(SSA(index).compile(2))
    with pytest.raises(ConfigurationError, match="per-obstacle"):
        PredictiveFilter(SSA(StateIndex(system, system.state[1])))
    with pytest.raises(ConfigurationError, match=r"Backup\.brake\(\)"):  # names the fix
        PredictiveFilter(SSA(index), backups=["brake"])
    with pytest.raises(ConfigurationError, match="distinct.*'brake', 'brake'"):
        PredictiveFilter(SSA(index), backups=[Backup.brake(), Backup.brake()])


def test_pickles_and_copies(tmp_path):
    pf = predictive(horizon=4)
    x, o, u = scene(np.random.default_rng(3))
    again = pickle.loads(pickle.dumps(pf))
    assert again(x, o, u).plan == pf(x, o, u).plan
    cp = pf.compile(8, cache_dir=tmp_path)
    cp2 = pickle.loads(pickle.dumps(cp))
    np.testing.assert_array_equal(cp2(x, o, u).u, cp(x, o, u).u)


def test_a_plan_that_holds_still_holds_one_step_later():
    """The gatekeeper argument, checked: where a plan of N steps holds and the obstacles
    move as predicted, its continuation (the backup's own control at the next state) holds
    as a plan of N - 1 steps there."""
    pf, shorter = predictive(horizon=8), predictive(horizon=7)
    rng, checked = np.random.default_rng(4), 0
    for _ in range(80):
        x, o, u_ref = scene(rng)
        res = pf(x, o, u_ref)
        if res.plan == "none" or not len(o):
            continue
        j = [b.name for b in pf.backups].index(res.backup)
        x1 = np.r_[x[:2] + x[2:] + res.u, x[2:] + res.u]
        o1 = np.c_[o[:, :2] + o[:, 2:], o[:, 2:]]
        plans, laws = shorter.plan_functions(len(o))
        mask = np.ones(len(o))
        u_next = np.asarray(laws(x1, o1.T, mask), dtype=float)[:, j]
        margins = np.asarray(plans[j](x1, o1.T, mask, u_next), dtype=float)
        assert margins.min() >= -1e-12, (res.plan, res.backup, margins)
        checked += 1
    assert checked > 40


def test_the_vector_environment_filters_in_one_batch(tmp_path):
    """Behind the vector wrapper, every environment's control and one-step status are
    those of the single call at its state."""
    import envs as environments

    pf = predictive(horizon=6).compile(8, cache_dir=tmp_path)
    venv = SafetyFilterWrapper(environments.ClusteredDynamicVectorEnv(4, sensing_range=0.3), pf)
    _, info = venv.reset(seed=0)
    codes = {"passthrough": 0, "projected": 1, "infeasible": 2}
    rng = np.random.default_rng(5)
    for _ in range(40):
        before = info
        actions = rng.uniform(-0.005, 0.005, (4, 2))
        _, _, term, trunc, info = venv.step(actions)
        for i in range(4):
            obs = before["obstacles"][i][before["obstacles_mask"][i]][:8]
            one = pf(before["robot_state"][i], obs, actions[i])
            np.testing.assert_allclose(info["u_applied"][i], one.u, atol=1e-12)
            assert info["one_step_status"][i] == codes[one.one_step_status]
            assert info["filter_status"][i] == codes[one.status]
        if (term | trunc).any():
            break


def test_a_rollout_shows_the_plan_step_by_step():
    """Its margins, minimised over the steps, are the plan function's; from a result's
    control and backup it holds with the result's margin; its states follow the model."""
    pf, rng = predictive(horizon=6), np.random.default_rng(5)
    failed = 0
    for _ in range(40):
        x, o, u_ref = scene(rng)
        res = pf(x, o, u_ref)
        k, slots = len(o), max(len(o), 1)
        padded, mask = np.zeros((slots, 4)), np.zeros(slots)
        padded[:k], mask[:k] = o, 1.0
        plans, _ = pf.plan_functions(slots)
        for j, u0 in ((0, u_ref), (len(pf.backups) - 1, rng.uniform(-0.04, 0.04, 2))):
            ro = pf.rollout(x, o, u0, pf.backups[j].name)
            mg = np.asarray(plans[j](x, padded.T, mask, u0)).reshape(-1)
            assert np.array_equal(ro.margins.min(axis=0), np.r_[mg[:k], mg[slots]])
            assert ro.states.shape == (7, 4) and ro.controls.shape == (6, 2)
            assert ro.obstacles.shape == (7, k, 4)
            np.testing.assert_allclose(ro.states[1], np.r_[x[:2] + x[2:] + u0, x[2:] + u0])
            np.testing.assert_allclose(ro.obstacles[-1, :, :2], o[:, :2] + 6 * o[:, 2:])
            failed += not ro.holds
            if not ro.holds:
                step = ro.first_failure
                assert ro.margins[step - 1].min() < 0 <= ro.margins[: step - 1].min(initial=1.0)
        if res.plan != "none":
            ro = pf.rollout(x, o, res.u, res.backup)
            assert ro.holds and ro.first_failure is None and ro.margin == res.margin
    assert failed  # some plans fail, and say where
    with pytest.raises(ConfigurationError, match="not one of"):
        pf.rollout(x, o, u_ref, "reverse")
    compiled = pf.compile(8)
    assert compiled.rollout(x, o, u_ref, 1).margin == pf.rollout(x, o, u_ref, 1).margin
