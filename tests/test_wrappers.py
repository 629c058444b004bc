"""The safety-filter wrapper (single and vector env) and the pictures."""

import shutil

import gymnasium as gym
import matplotlib.image as mpimg
import numpy as np
import pytest

from envs import (
    ClusteredDynamicEnv,
    ClusteredDynamicVectorEnv,
    SafetyFilterVectorWrapper,
    SafetyFilterWrapper,
    plot_trajectory,
    record_episode,
)
from safefilter import SSA, ControlAffineSystem, ObstacleModel, SafetyIndex


@pytest.fixture(scope="module")
def ssa():
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), 0.12, 1.0)
    return SSA(index, eta=0.5)


def _head_on(env):
    """Robot moving up at full speed, an obstacle just ahead moving down."""
    w = env.unwrapped.world
    w.robot[0] = [0.0, -0.3, 0.0, 0.02]
    w.set_obstacles(0, [[0.0, -0.16]], [[0.0, -0.005]])


def test_wrapper_acts_and_counts(ssa):
    env = SafetyFilterWrapper(ClusteredDynamicEnv(), ssa)
    np.testing.assert_allclose(env.action_space.high, [0.005, 0.005])
    _, info = env.reset(seed=0)
    assert info["interventions"] == 0 and info["infeasible_steps"] == 0
    _head_on(env)
    env.step(np.zeros(2))  # refresh the wrapper's view of the constructed state
    state = env._state
    action = np.array([0.0, 0.005])
    expected = ssa(state["robot_state"], state["obstacles"], action)
    assert expected.status == "projected"
    _, _, _, _, info = env.step(action)
    np.testing.assert_array_equal(info["u_ref"], action)
    np.testing.assert_array_equal(info["u_applied"], expected.u)
    assert info["filter_status"] == "projected" and info["slack"] == 0.0
    assert info["u_applied"][1] < 0  # braking, beyond the policy's own range
    assert info["interventions"] == env.interventions >= 1
    assert info["infeasible_steps"] == 0
    env.reset(seed=1)
    assert env.interventions == 0


def test_wrapper_counts_infeasible_steps(ssa):
    env = SafetyFilterWrapper(ClusteredDynamicEnv(), ssa)
    env.reset(seed=0)
    w = env.unwrapped.world
    w.robot[0] = [0.0, 0.0, 0.0, 0.0]
    w.set_obstacles(
        0,
        [[0.05, 0], [-0.05, 0], [0, 0.05], [0, -0.05]],
        [[-0.02, 0], [0.02, 0], [0, -0.02], [0, 0.02]],
    )
    _, _, _, _, first = env.step(np.zeros(2))
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["filter_status"] == "infeasible" and info["slack"] > 0
    assert info["infeasible_steps"] >= 1
    conflict = info["conflict"]  # which sensed obstacles (nearest first) close the pocket
    assert conflict is not None and conflict.obstacles >= 2
    assert all(
        m.obstacle < len(first["obstacles"]) for m in conflict.members if m.obstacle is not None
    )
    assert conflict.proof()[1] < 0


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_both_wrappers_say_how_many_obstacles_close_the_pocket(ssa, tmp_path):
    fast = ssa.compile(max_obstacles=8, cache_dir=tmp_path)
    pocket = (
        [[0.05, 0], [-0.05, 0], [0, 0.05], [0, -0.05]],
        [[-0.02, 0], [0.02, 0], [0, -0.02], [0, 0.02]],
    )
    env = SafetyFilterWrapper(ClusteredDynamicEnv(), fast)
    env.reset(seed=0)
    env.unwrapped.world.robot[0] = [0.0, 0.0, 0.0, 0.0]
    env.unwrapped.world.set_obstacles(0, *pocket)
    env.step(np.zeros(2))
    info = env.step(np.zeros(2))[4]
    assert info["filter_status"] == "infeasible" and info["conflict"].obstacles >= 2
    venv = SafetyFilterWrapper(ClusteredDynamicVectorEnv(2), fast)
    venv.reset(seed=0)
    venv.unwrapped.world.robot[0] = [0.0, 0.0, 0.0, 0.0]
    venv.unwrapped.world.set_obstacles(0, *pocket)
    venv.step(np.zeros((2, 2)))
    vinfo = venv.step(np.zeros((2, 2)))[4]
    assert vinfo["filter_status"][0] == 2
    assert vinfo["conflict_obstacles"][0] == info["conflict"].obstacles
    assert (vinfo["conflict_obstacles"] == -1).tolist() == (vinfo["filter_status"] != 2).tolist()


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_vector_wrapper_compiled_equals_uncompiled(ssa, tmp_path):
    fast = ssa.compile(max_obstacles=8, cache_dir=tmp_path)
    runs = []
    for filt in (fast, ssa):
        env = SafetyFilterWrapper(ClusteredDynamicVectorEnv(4, max_episode_steps=150), filt)
        assert isinstance(env, SafetyFilterVectorWrapper)
        obs, _ = env.reset(seed=9)
        rng = np.random.default_rng(0)
        trace = []
        for _ in range(400):
            a = rng.uniform(-0.005, 0.005, (4, 2)) + [0, 0.004]
            obs, r, te, tr, info = env.step(a)
            trace.append((obs, info["u_applied"], info["filter_status"], info["interventions"]))
        runs.append(trace)
        assert info["interventions"].max() > 0
    for (o1, u1, s1, c1), (o2, u2, s2, c2) in zip(*runs, strict=True):
        np.testing.assert_allclose(o1, o2, atol=1e-9)
        np.testing.assert_allclose(u1, u2, atol=1e-9)
        np.testing.assert_array_equal(s1, s2)
        np.testing.assert_array_equal(c1, c2)


def test_vector_wrapper_resets_counters_with_the_episode(ssa):
    env = SafetyFilterWrapper(ClusteredDynamicVectorEnv(2, max_episode_steps=30), ssa)
    env.reset(seed=0)
    up = np.tile([0.0, 0.005], (2, 1))  # at full speed this breaks |v + u| <= 0.02: projected
    for _ in range(30):
        *_, te, tr, info = env.step(up)
    assert tr.all() and (info["interventions"] > 0).all()
    *_, info = env.step(up)  # the autoreset step: its action is ignored, counts start over
    assert (info["interventions"] == 0).all() and (info["filter_status"] == 0).all()
    *_, info = env.step(up)
    assert (info["interventions"] <= 1).all()


def test_rgb_array_frame():
    env = gym.make("ClusteredDynamic-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 5  # something was drawn
    env.close()


def test_trajectory_picture(ssa, tmp_path):
    env = SafetyFilterWrapper(gym.make("ClusteredDynamic-v0"), ssa)
    episode = record_episode(env, lambda obs: np.array([0.0, 0.005]), seed=2, max_steps=200)
    assert episode.robot.shape == (len(episode.acted), 2)
    assert episode.obstacles.shape == (len(episode.acted), 50, 2)
    assert episode.acted.any()
    path = plot_trajectory(episode, tmp_path / "traj.png")
    image = mpimg.imread(path)
    assert image.shape[0] > 300 and image.shape[1] > 300


def test_leaving_the_control_set_is_not_a_safety_intervention(ssa):
    """At its speed limit, pushing on, with nothing near: projected onto U(x), not counted."""
    x = np.array([0.0, -0.5, 0.0, 0.02])
    res = ssa(x, np.zeros((0, 4)), np.array([0.0, 0.005]))
    assert res.status == "projected" and res.intervened and not res.safety_intervened
    env = SafetyFilterWrapper(ClusteredDynamicEnv(), ssa)
    env.reset(seed=0)
    w = env.unwrapped.world
    w.set_obstacles(0, np.zeros((0, 2)))  # every obstacle parked far away
    w.robot[0] = x
    env.step(np.zeros(2))  # refresh the wrapper's view of the constructed state
    _, _, _, _, info = env.step(np.array([0.0, 0.005]))
    assert info["filter_status"] == "projected" and not info["safety_intervened"]
    assert info["interventions"] == 0 and info["projections"] == 1
    _head_on(env)
    env.step(np.zeros(2))
    _, _, _, _, info = env.step(np.array([0.0, 0.005]))
    assert info["safety_intervened"] and info["interventions"] == 1


@pytest.mark.parametrize("vector", [False, True])
def test_the_wrapper_gives_an_action_the_authority_the_environment_gives_it(ssa, vector):
    """Out of range, an action is clipped as the bare environment clips it (the filter
    sees the clipped one, and only safety moves it further); booleans, NaN and wrong
    shapes are refused as the bare environment refuses them."""
    if vector:
        bare, wrapped = (
            ClusteredDynamicVectorEnv(2),
            SafetyFilterWrapper(ClusteredDynamicVectorEnv(2), ssa),
        )
    else:
        bare, wrapped = ClusteredDynamicEnv(), SafetyFilterWrapper(ClusteredDynamicEnv(), ssa)
    n = (2,) if vector else ()
    for env in (bare, wrapped):
        env.reset(seed=5)
    for action in (0.006, 1.0, -3.0):  # the robot far from every obstacle: nothing binds
        a = np.full((*n, 2), action)
        obs_bare = bare.step(a)[0]
        obs, _, _, _, info = wrapped.step(a)
        np.testing.assert_array_equal(obs, obs_bare)  # the same authority, to the bit
        np.testing.assert_array_equal(info["u_ref"], np.clip(a, -0.005, 0.005))
        assert not np.any(info["safety_intervened"])
    shape = (*n, 2)
    for bad in (np.ones(shape, bool), np.full(shape, np.nan), np.zeros((3,))):
        for env in (bare, wrapped):
            with pytest.raises(ValueError):
                env.step(bad)
