"""The environment as generic RL libraries find it: the learner's action space, float32
observations, checkers without warnings, a base install that imports it."""

import contextlib
import json
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import ClusteredDynamicEnv, ClusteredDynamicVectorEnv, SafetyFilterWrapper
from safefilter import SSA, ControlAffineSystem, ObstacleModel, SafetyIndex

ROOT = Path(__file__).resolve().parents[1]
WRAPPED = "is different from the unwrapped version"  # check_env's note on any wrapper


@pytest.fixture(scope="module")
def ssa():
    system = ControlAffineSystem.double_integrator(2, 0.04, 0.02, one_step=True)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), 0.12, 1.0)
    return SSA(index, eta=0.5)


def test_action_space_is_the_learners_and_step_clips_to_it():
    env = ClusteredDynamicEnv()
    assert env.action_space.dtype == np.float32
    np.testing.assert_allclose(env.action_space.high, [0.005, 0.005])
    np.testing.assert_allclose(env.filter_action_space.high, [0.04, 0.04])
    assert env.policy_action_space is env.action_space
    speeds = {}
    for mode in ("policy", "filter"):
        env.reset(seed=1)
        for _ in range(3):
            if mode == "filter":
                with env.filter_authority():
                    env.step(np.array([0.0, 0.03]))
            else:
                env.step(np.array([0.0, 0.03]))
        speeds[mode] = env.world.robot[0, 3]
    assert speeds["policy"] == pytest.approx(0.015)  # clipped to 0.005 a step
    assert speeds["filter"] == pytest.approx(0.02)  # 0.03 a step, then the speed limit
    env.reset(seed=1)
    with env.filter_authority():
        env.step(np.array([0.0, 1.0]))  # even the filter's authority is clipped, to 0.04
    assert env.world.robot[0, 3] == pytest.approx(0.02)


def test_vector_env_clips_the_same_way():
    vec = ClusteredDynamicVectorEnv(3)
    assert vec.single_action_space.dtype == np.float32
    np.testing.assert_allclose(vec.single_action_space.high, [0.005, 0.005])
    np.testing.assert_allclose(vec.single_filter_action_space.high, [0.04, 0.04])
    single = ClusteredDynamicEnv()
    actions = np.array([[0.0, 0.03], [0.0, -0.2], [0.004, 0.002]])
    for authority in (False, True):
        vec.reset(seed=4)
        with vec.filter_authority() if authority else contextlib.nullcontext():
            obs_v = vec.step(actions)[0]
        for i in range(3):
            single.reset(seed=4 + i)
            with single.filter_authority() if authority else contextlib.nullcontext():
                obs_s = single.step(actions[i])[0]
            np.testing.assert_array_equal(obs_v[i], obs_s)


def test_observations_are_float32_by_default_and_float64_on_request():
    env = ClusteredDynamicEnv()
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert info["robot_state"].dtype == np.float64  # what filters read stays double
    wide = ClusteredDynamicEnv(observation_dtype="float64")
    obs64, _ = wide.reset(seed=0)
    assert obs64.dtype == np.float64 and wide.observation_space.contains(obs64)
    np.testing.assert_array_equal(obs64.astype(np.float32), obs)
    vec = ClusteredDynamicVectorEnv(2)
    assert vec.reset(seed=0)[0].dtype == np.float32
    with pytest.raises(ValueError, match="observation_dtype"):
        ClusteredDynamicEnv(observation_dtype="float16")


def test_gymnasium_check_env_has_nothing_to_say(ssa):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make("ClusteredDynamic-v0").unwrapped)
        check_env(SafetyFilterWrapper(gym.make("ClusteredDynamic-v0"), ssa.compile()))
        check_env(
            gym.wrappers.RescaleAction(  # float32 bounds: float64 ones make gymnasium warn
                SafetyFilterWrapper(gym.make("ClusteredDynamic-v0"), ssa),
                np.float32(-1.0),
                np.float32(1.0),
            )
        )
    said = [str(w.message) for w in caught if WRAPPED not in str(w.message)]
    assert said == []


def test_stable_baselines3_check_env_only_advises_normalising(ssa):
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    env = SafetyFilterWrapper(gym.make("ClusteredDynamic-v0"), ssa.compile())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3.check_env(env)
    said = [str(w.message) for w in caught]
    assert len(said) == 1 and "normalized Box action space" in said[0], said
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3.check_env(gym.wrappers.RescaleAction(env, np.float32(-1.0), np.float32(1.0)))
    assert [str(w.message) for w in caught] == []


def test_vector_wrapper_spaces_and_observations(ssa):
    vec = envs.SafetyFilterWrapper(ClusteredDynamicVectorEnv(4), ssa.compile())
    obs, _ = vec.reset(seed=0)
    assert vec.single_action_space == ClusteredDynamicVectorEnv(1).single_action_space
    for _ in range(20):
        assert vec.observation_space.contains(obs)
        obs, *_, info = vec.step(vec.action_space.sample())
    assert obs.dtype == np.float32


def test_vector_wrapper_does_not_filter_states_it_discards(ssa):
    """A sub-environment whose episode ended resets on this step and ignores its action:
    its final state (here: an obstacle on the robot) is not the filter's business."""
    vec = envs.SafetyFilterWrapper(ClusteredDynamicVectorEnv(2), ssa.compile())
    vec.reset(seed=0)
    vec._ended[:] = [True, False]
    info = vec._info
    info["obstacles"][0, 0] = np.r_[info["robot_state"][0, :2], 0.0, 0.0]  # d = 0: undefined
    info["obstacles_mask"][0, 0] = True
    obs, reward, *_ = vec.step(np.zeros((2, 2)))
    assert reward[0] == 0.0  # the reset step


def test_base_install_imports_safefilter_envs_and_verify():
    """With only the base dependencies importable (the rest blocked), the packages that
    need nothing more import, and rl says which extra it needs."""
    blocked = ["matplotlib", "torch", "scipy", "hypothesis", "tqdm", "ray", "stable_baselines3",
               "cvxopt", "nbclient", "jax", "cbfpy"]  # fmt: skip
    code = f"""
import importlib, sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {blocked!r}:
            raise ImportError("blocked: " + name)
sys.meta_path.insert(0, Block())
import safefilter, envs, verify, gymnasium
env = gymnasium.make("ClusteredDynamic-v0")
env.reset(seed=0)
env.step(env.action_space.sample())
try:
    import rl
except ImportError as exc:
    print("rl:", exc)
"""
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert "[all]" in out.stdout


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="needs a git checkout")
@pytest.mark.parametrize("variant, name", [("RL", "rl"), ("SSA+RL", "ssa-rl")])
@pytest.mark.slow
def test_runner_records_are_what_they_were_before_the_api_change(variant, name):
    """The runner's records now and with the code before the learner's action space and
    float32 observations (commit 2a858de, run from a snapshot of it on this machine: the
    fixture's numbers were written on another kind of CPU, whose matmuls round
    otherwise): the same numbers, episode by episode (but the fields the runner records
    since, ``rl.records.ADDED_LATER``)."""
    from rl.provenance import REPO, rerun, snapshot
    from rl.records import ADDED_LATER

    fixture = ROOT / "tests" / "data" / "records_before_env_api" / f"{name}-seed0.jsonl"
    header = json.loads(fixture.read_text().splitlines()[0])["header"]
    assert header["config"]["variant"] == variant and header["commit"].startswith("2a858de")

    def records(code):
        got = rerun(code, header["config"], 4)
        return [{k: v for k, v in r.items() if k not in ("wall_time", *ADDED_LATER)} for r in got]

    now = records(REPO)
    assert now == records(snapshot(header["commit"]))
    if variant == "SSA+RL":  # past the warm-up: TD3 updates are in these records
        assert sum(r["steps"] for r in now) > 1024


@pytest.mark.parametrize("bad", [1.0, True, "3"])
def test_vector_env_sizes_must_be_integers(bad):
    with pytest.raises(TypeError, match="num_envs must be a positive integer"):
        ClusteredDynamicVectorEnv(bad)


def test_environment_nits_are_clear_errors(ssa):
    env = ClusteredDynamicEnv()
    with pytest.raises(ValueError, match="reset takes no options"):
        env.reset(options="x")
    with pytest.raises(ValueError, match="reset takes no options"):
        ClusteredDynamicVectorEnv(2).reset(options={"a": 1})
    env.reset(seed=0, options={})
    with pytest.raises(ValueError, match="not booleans"):
        env.step(np.array([True, False]))
    with pytest.raises(ValueError, match="masked array"):
        env.step(np.ma.array([0.0, 0.001], mask=[True, False]))
    wrapped = SafetyFilterWrapper(ClusteredDynamicEnv(), ssa)
    wrapped.reset(seed=0)
    from safefilter import InputTypeError

    with pytest.raises(InputTypeError, match="u_ref is None"):
        wrapped.step(None)
    with pytest.raises(InputTypeError, match="u_ref is None"):
        ssa(np.zeros(4), np.zeros((0, 4)), None)
    with pytest.raises(InputTypeError, match="masked array"):
        ssa(np.zeros(4), np.ma.array(np.zeros((1, 4)), mask=True), np.zeros(2))
