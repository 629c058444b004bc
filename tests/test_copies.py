"""Filters, compiled filters and environments pickle and deep-copy by what defines them;
a compiled filter means the filter it was compiled from, or refuses to compile."""

import copy
import multiprocessing
import pickle
import shutil
from concurrent.futures import ProcessPoolExecutor

import gymnasium as gym
import numpy as np
import pytest
from conftest import random_scene
from gymnasium.utils.env_checker import check_env

import envs
from safefilter import (
    CBF,
    SSA,
    AdaptedSSA,
    CodegenError,
    LinearCBF,
    ProbabilisticShield,
    SafetyIndex,
)

needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")


def scenes(n, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x, obs = random_scene(rng, int(rng.integers(0, 5)), spread=0.1)
        yield x, obs, rng.uniform(-0.01, 0.01, 2)


def same_results(a, b, n=200):
    for x, obs, u in scenes(n):
        ra, rb = a(x, obs, u), b(x, obs, u)
        assert ra.status == rb.status
        np.testing.assert_array_equal(ra.u, rb.u)
        np.testing.assert_array_equal(ra.phi, rb.phi)
        assert ra.slack == rb.slack


@pytest.fixture(scope="module")
def all_filters(paper_system, obstacle, paper_index, unicycle_index):
    return {
        "ssa": SSA(paper_index),
        "adapted": AdaptedSSA(paper_index, horizon=4),
        "cbf": CBF(paper_index, gamma=0.3),
        "linear_cbf": LinearCBF(paper_system, obstacle, d_min=0.1),
        "shield": ProbabilisticShield(paper_index),
        "robot_only": SSA(SafetyIndex.distance(paper_system, obstacle, 0.12, 1.0, robot_only=True)),
    }


@pytest.mark.parametrize("name", ["ssa", "adapted", "cbf", "linear_cbf", "shield", "robot_only"])
def test_filters_pickle_and_deepcopy(all_filters, name):
    filt = all_filters[name]
    for clone in (pickle.loads(pickle.dumps(filt)), copy.deepcopy(filt)):
        assert type(clone) is type(filt)
        assert clone.index.system is clone.system  # shared objects stay shared
        same_results(filt, clone)


def test_unicycle_index_pickles(unicycle_index):
    filt = SSA(unicycle_index)
    clone = pickle.loads(pickle.dumps(filt))
    x, obs = np.array([0.0, 0.0, 0.3, 0.5]), np.array([[0.2, 0.1, 0.0, -0.1]])
    np.testing.assert_array_equal(filt(x, obs, [0.1, 0.2]).u, clone(x, obs, [0.1, 0.2]).u)


@needs_cc
@pytest.mark.parametrize("name", ["ssa", "adapted", "cbf", "linear_cbf"])
def test_compiled_filters_pickle_and_deepcopy(all_filters, name, tmp_path):
    fast = all_filters[name].compile(4, cache_dir=tmp_path)
    for clone in (pickle.loads(pickle.dumps(fast)), copy.deepcopy(fast)):
        assert clone.library_path == fast.library_path and clone.cache_hit
        same_results(fast, clone)


def _filter_in_worker(fast, problems):
    return [fast(*p).u for p in problems]


@needs_cc
@pytest.mark.slow
def test_compiled_filter_travels_to_a_spawned_process(paper_index, tmp_path):
    fast = SSA(paper_index).compile(4, cache_dir=tmp_path)
    problems = list(scenes(50, seed=3))
    ctx = multiprocessing.get_context("spawn")  # nothing inherited: only the pickle travels
    with ProcessPoolExecutor(1, mp_context=ctx) as pool:
        remote = pool.submit(_filter_in_worker, fast, problems).result(timeout=120)
    for got, p in zip(remote, problems, strict=True):
        np.testing.assert_array_equal(got, fast(*p).u)


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_environments_pickle_and_continue_identically(paper_index, backend):
    single = envs.SafetyFilterWrapper(
        gym.make("ClusteredDynamic-v0", backend=backend), SSA(paper_index)
    )
    vector = envs.ClusteredDynamicVectorEnv(3, backend=backend)
    single.reset(seed=4)
    vector.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(30):
        single.step(rng.uniform(-0.005, 0.005, 2))
        vector.step(rng.uniform(-0.04, 0.04, (3, 2)))
    for env, act in ((single, (2,)), (vector, (3, 2))):
        clones = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
        for _ in range(100):
            a = rng.uniform(-0.005, 0.005, act)
            want = env.step(a)
            for clone in clones:
                got = clone.step(a)
                np.testing.assert_array_equal(got[0], want[0])
                np.testing.assert_array_equal(got[1], want[1])


@needs_cc
@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")
def test_check_env_on_the_filter_wrapper(paper_index, tmp_path):
    check_env(
        envs.SafetyFilterWrapper(
            gym.make("ClusteredDynamic-v0"), SSA(paper_index).compile(8, cache_dir=tmp_path)
        ),
        skip_render_check=True,
    )


class WeightedSSA(SSA):
    def metric(self, x, obstacles):
        return np.diag([1.0, 4.0])


class LateSSA(SSA):
    def _select(self, phi):
        return phi >= 0.5


class AllSSA(SSA):
    constrain_all = True  # data the generator reads: compiles to the same filter


@needs_cc
@pytest.mark.parametrize("cls", [WeightedSSA, LateSSA])
def test_overridden_decision_rules_refuse_to_compile(paper_index, cls):
    with pytest.raises(CodegenError, match=r"overrides (metric|_select).*uncompiled"):
        cls(paper_index).compile(4)


@needs_cc
def test_instance_override_refuses_to_compile(paper_index):
    filt = SSA(paper_index)
    filt.metric = lambda x, obstacles: np.diag([1.0, 4.0])
    with pytest.raises(CodegenError, match="overrides metric"):
        filt.compile(4)


@needs_cc
def test_data_level_variation_compiles_to_the_same_filter(paper_index, tmp_path):
    filt = AllSSA(paper_index)
    fast = filt.compile(4, cache_dir=tmp_path)
    for x, obs, u in scenes(300, seed=5):
        slow, quick = filt(x, obs, u), fast(x, obs, u)
        assert slow.status == quick.status
        np.testing.assert_allclose(quick.u, slow.u, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(quick.active, slow.active)
