"""The clustered dynamic environment: the gymnasium contract, determinism, the vector
form against the single one, and the dynamics on constructed cases."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import ClusteredDynamicEnv, ClusteredDynamicVectorEnv

ENV_ID = "ClusteredDynamic-v0"


def policy_actions(seed, steps, n=None, up=0.003):
    """Random actions in the policy's range, biased upward so episodes end."""
    rng = np.random.default_rng(seed)
    shape = (steps, 2) if n is None else (steps, n, 2)
    a = rng.uniform(-0.005, 0.005, shape)
    a[..., 1] += up
    return np.clip(a, -0.005, 0.005)


def test_check_env_passes():
    check_env(gym.make(ENV_ID).unwrapped, skip_render_check=False)


def test_registration_sets_the_time_limit():
    env = gym.make(ENV_ID)
    assert env.spec.max_episode_steps == 1000
    assert isinstance(env.unwrapped, ClusteredDynamicEnv)


def test_defaults_are_the_papers():
    env = ClusteredDynamicEnv()
    assert env.cfg.num_obstacles == 50 and env.cfg.sensing_range == 0.18
    np.testing.assert_allclose(env.action_space.high, [0.005, 0.005])  # the learner's
    np.testing.assert_allclose(env.filter_action_space.high, [0.04, 0.04])  # a filter's
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs[:4], [0.0, -1.0, 0.0, 0.0])
    assert obs.shape == (6,) and info["robot_state"].tolist() == [0.0, -1.0, 0.0, 0.0]


def test_unknown_option_is_named():
    with pytest.raises(TypeError, match="sensing_rang"):
        ClusteredDynamicEnv(sensing_rang=0.2)


def _rollout(env, actions):
    out = []
    obs, _ = env.reset(seed=123)
    out.append(obs)
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out.append(np.r_[obs, r, te, tr, info["obstacles"].ravel()[:8]])
        if te or tr:
            obs, _ = env.reset()
            out.append(obs)
    return out


def test_same_seed_same_episode_bit_for_bit():
    actions = policy_actions(0, 500)
    first, second = _rollout(gym.make(ENV_ID), actions), _rollout(gym.make(ENV_ID), actions)
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a, b)
    other = gym.make(ENV_ID)
    other.reset(seed=124)
    assert not np.array_equal(other.unwrapped.obstacle_states, _obstacles_after_reset(123))


def _obstacles_after_reset(seed):
    env = ClusteredDynamicEnv()
    env.reset(seed=seed)
    return env.obstacle_states


def test_vector_env_determinism():
    def run():
        env = ClusteredDynamicVectorEnv(8)
        obs, _ = env.reset(seed=5)
        trace = [obs]
        for a in policy_actions(1, 500, 8):
            obs, rew, term, trunc, _ = env.step(a)
            trace.append(np.c_[obs, rew, term, trunc])
        return trace

    for a, b in zip(run(), run(), strict=True):
        assert np.array_equal(a, b)


def test_vector_env_matches_single_envs_step_for_step():
    n, steps, limit = 6, 1500, 120
    vec = ClusteredDynamicVectorEnv(n, max_episode_steps=limit)
    singles = [gym.make(ENV_ID, max_episode_steps=limit) for _ in range(n)]
    obs, infos = vec.reset(seed=40)
    for i, s in enumerate(singles):
        o, info = s.reset(seed=40 + i)
        assert np.array_equal(o, obs[i])
    ended = [False] * n
    outcomes = {"terminated": 0, "truncated": 0}
    for a in policy_actions(2, steps, n, up=0.0015):
        obs, rew, term, trunc, infos = vec.step(a)
        for i, s in enumerate(singles):
            if ended[i]:  # gymnasium NEXT_STEP autoreset: this step resets
                o, info = s.reset()
                r, te, tr = 0.0, False, False
            else:
                o, r, te, tr, info = s.step(a[i])
            ended[i] = te or tr
            assert np.array_equal(o, obs[i])
            assert (r, te, tr) == (rew[i], term[i], trunc[i])
            k = int(infos["num_sensed"][i])
            assert len(info["obstacles"]) == k
            np.testing.assert_array_equal(
                infos["obstacles"][i][infos["obstacles_mask"][i]],
                info["obstacles"][: vec.cfg.max_sensed],
            )
            outcomes["terminated"] += te
            outcomes["truncated"] += tr
    assert outcomes["terminated"] > 0 and outcomes["truncated"] > 0


# -- the dynamics, on constructed cases -------------------------------------------------
def _quiet_env(**kw):
    """An env whose obstacles are parked far from the robot (in the field's corner)."""
    env = ClusteredDynamicEnv(**kw)
    env.reset(seed=0)
    env.world.set_obstacles(0, np.zeros((0, 2)))
    return env


def test_wrap_around_and_wrap_aware_distance():
    env = _quiet_env()
    env.world.robot[0] = [0.99, 0.0, 0.02, 0.0]
    obs, *_, info = env.step(np.zeros(2))
    assert obs[0] == pytest.approx(-0.99)
    env.world.set_obstacles(0, [[0.95, 0.0]])  # across the boundary from x = -0.99
    obs, *_, info = env.step(np.zeros(2))
    assert obs[0] == pytest.approx(-0.97)
    assert info["min_distance"] == pytest.approx(0.08)
    assert obs[4] == pytest.approx(0.08)  # x - x_o to the nearest image
    assert info["obstacles"][0, 0] == pytest.approx(0.95 - 2.0)  # seen across the edge


def test_y_clamp_and_velocity_clipping():
    env = _quiet_env()
    with env.filter_authority():  # a filter's authority: 0.04 per step
        obs, *_ = env.step(np.array([0.04, -0.04]))
    assert obs[2] == pytest.approx(0.02) and obs[3] == pytest.approx(-0.02)  # clipped to 0.02
    assert obs[1] == -1.0  # clamped from below
    with env.filter_authority():
        obs, *_ = env.step(np.array([-1.0, 0.0]))  # beyond even a filter's: clipped to 0.04
    assert obs[2] == pytest.approx(-0.02)
    obs, *_ = env.step(np.array([1.0, 0.0]))  # the learner's authority: clipped to 0.005
    assert obs[2] == pytest.approx(-0.015)


def test_obstacle_leaving_the_field_respawns_clear_of_the_robot():
    env = _quiet_env()
    w = env.world
    w.set_obstacles(0, [[0.9, 0.9]] * 3 + [[0.949, 0.0]], [[0.0, 0.0]] * 3 + [[0.01, 0.0]])
    spawns = w.spawns[0, 3]
    env.step(np.zeros(2))
    assert w.spawns[0, 3] == spawns + 1 and w.t0[0, 3] == w.t[0]
    p = w.obstacle_pos[0, 3]
    assert -0.95 <= p[0] <= 0.95 and -0.95 <= p[1] <= 1.0
    assert np.hypot(*(p - w.robot[0, :2])) >= 0.15
    np.testing.assert_array_equal(w.obstacle_vel[0, 3], w.b[0, 3])


def test_goal_terminates_with_success():
    env = _quiet_env()
    env.world.robot[0] = [0.0, 0.99, 0.0, 0.02]
    _, r, te, tr, info = env.step(np.zeros(2))
    assert (r, te, tr, info["success"], info["collision"]) == (2000.0, True, False, True, False)


def test_collision_terminates_with_cost():
    env = _quiet_env()
    env.world.robot[0] = [0.0, -0.5, 0.0, 0.0]
    env.world.set_obstacles(0, [[0.0, -0.475]])  # 0.025 from the robot at rest
    _, r, te, tr, info = env.step(np.zeros(2))
    assert (r, te, tr, info["collision"], info["cost"]) == (-500.0, True, False, True, 1.0)
    assert info["min_distance"] == pytest.approx(0.025)


def test_time_limit_truncates_not_terminates():
    env = gym.make(ENV_ID, max_episode_steps=20)
    env.reset(seed=0)
    env.unwrapped.world.set_obstacles(0, np.zeros((0, 2)))
    for _ in range(20):
        _, r, te, tr, info = env.step(np.zeros(2))
    assert (te, tr, r) == (False, True, 0.0)


def test_sensed_obstacles_sorted_and_in_range():
    env = ClusteredDynamicEnv()
    env.reset(seed=3)
    for a in policy_actions(3, 300):
        *_, te, tr, info = env.step(a)
        d = np.hypot(*(info["obstacles"][:, :2] - info["robot_state"][:2]).T)
        assert np.all(d < 0.18) and np.all(np.diff(d) >= 0)
        if te:
            break


def test_env_import_registers_once():
    import importlib

    importlib.reload(envs)
    assert ENV_ID in gym.registry


# -- the compiled world against the NumPy reference ----------------------------------
needs_cc = pytest.mark.skipif(__import__("shutil").which("cc") is None, reason="needs cc")


@needs_cc
def test_c_world_equals_numpy_world_bit_for_bit():
    n = 16
    envs_ = {
        b: ClusteredDynamicVectorEnv(n, max_episode_steps=200, backend=b) for b in ("c", "numpy")
    }
    assert envs_["c"].world.backend == "c" and envs_["numpy"].world.backend == "numpy"
    results = {b: [e.reset(seed=77)] for b, e in envs_.items()}
    for a in policy_actions(4, 600, n, up=0.002):
        for b, e in envs_.items():
            results[b].append(e.step(a))
    respawns = envs_["c"].world.spawns.sum()
    assert respawns > n * 50  # respawns and autoresets were exercised
    for rc, rn in zip(results["c"], results["numpy"], strict=True):
        for xc, xn in zip(rc, rn, strict=True):
            if isinstance(xc, dict):
                for key in xc:
                    np.testing.assert_array_equal(xc[key], xn[key], err_msg=key)
            else:
                np.testing.assert_array_equal(xc, xn)
    np.testing.assert_array_equal(envs_["c"].world.obstacle_pos, envs_["numpy"].world.obstacle_pos)


@needs_cc
def test_two_compiled_worlds_do_not_share_state():
    first, second = ClusteredDynamicEnv(backend="c"), ClusteredDynamicEnv(backend="c")
    ref = ClusteredDynamicEnv(backend="numpy")
    for e in (first, second, ref):
        e.reset(seed=1)
    second.reset(seed=2)
    for a in policy_actions(5, 100):
        o1, *_ = first.step(a)
        second.step(-a)
        o_ref, *_ = ref.step(a)
        assert np.array_equal(o1, o_ref)
