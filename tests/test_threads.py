"""Separate objects are independent across threads; one object shared is safe or raises.

Each test compares what threads computed with the same work done serially: before the C
code kept its state per call, two compiled copies of one filter shared row buffers (wrong
controls, false EmptyControlSetError) and two vector environments crashed the process.
"""

import shutil
import threading

import numpy as np
import pytest
from conftest import random_scene

from envs import ClusteredDynamicVectorEnv
from safefilter import SSA, AdaptedSSA

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
SLOTS = 8


def batch_problems(n, seed):
    rng = np.random.default_rng(seed)
    x, o = np.zeros((n, 4)), np.zeros((n, SLOTS, 4))
    mask = np.zeros((n, SLOTS))
    for i in range(n):
        k = int(rng.integers(0, SLOTS + 1))
        x[i], obs = random_scene(rng, k, spread=0.07 if i % 3 == 0 else 0.15)
        o[i, :k], mask[i, :k] = obs, 1
    return x, o, mask, rng.uniform(-0.04, 0.04, (n, 2))


def run_threads(targets):
    errors, threads = [], []
    for fn in targets:

        def body(fn=fn):
            try:
                fn()
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads.append(threading.Thread(target=body))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors


@pytest.mark.parametrize("make", [SSA, AdaptedSSA], ids=["ssa", "adapted"])
def test_two_compiled_copies_batch_in_threads_as_serially(paper_index, tmp_path, make):
    copies = [make(paper_index).compile(SLOTS, cache_dir=tmp_path) for _ in range(2)]
    assert copies[0].library_path == copies[1].library_path  # one library, shared
    problems = [batch_problems(20_000, seed) for seed in (1, 2)]
    serial = [c.batch(*p) for c, p in zip(copies, problems, strict=True)]
    for _ in range(3):
        got = [None, None]

        def work(i, got=got):
            got[i] = copies[i].batch(*problems[i])

        run_threads([lambda: work(0), lambda: work(1)])
        for want, res in zip(serial, got, strict=True):
            np.testing.assert_array_equal(res.u, want.u)
            np.testing.assert_array_equal(res.status_code, want.status_code)
            np.testing.assert_array_equal(res.slack, want.slack)


def test_one_compiled_filter_shared_by_threads_single_calls(paper_index, tmp_path):
    fast = SSA(paper_index).compile(SLOTS, cache_dir=tmp_path)
    rng = np.random.default_rng(3)
    scenes = [random_scene(rng, int(rng.integers(0, SLOTS + 1)), 0.1) for _ in range(3000)]
    refs = [rng.uniform(-0.04, 0.04, 2) for _ in scenes]
    serial = [fast(x, o, u).u for (x, o), u in zip(scenes, refs, strict=True)]
    out = {}

    def work(tid, order):
        out[tid] = {i: fast(*scenes[i], refs[i]).u for i in order}

    orders = [range(len(scenes)), range(len(scenes) - 1, -1, -1), range(0, len(scenes), 2)]
    run_threads([lambda t=t, o=o: work(t, o) for t, o in enumerate(orders)])
    for res in out.values():
        for i, u in res.items():
            np.testing.assert_array_equal(u, serial[i])


def test_two_vector_envs_step_in_threads_as_serially():
    def rollout(seed):
        env = ClusteredDynamicVectorEnv(256)
        assert env.world.backend == "c"
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        trace = [obs]
        for _ in range(150):
            obs, *_ = env.step(rng.uniform(-0.04, 0.04, (256, 2)))
            trace.append(obs)
        return np.array(trace)

    serial = [rollout(s) for s in (10, 20)]
    got = [None, None]

    def work(i, seed):
        got[i] = rollout(seed)

    run_threads([lambda: work(0, 10), lambda: work(1, 20)])
    for want, res in zip(serial, got, strict=True):
        np.testing.assert_array_equal(res, want)


def test_one_env_used_from_two_threads_at_once_raises():
    env = ClusteredDynamicVectorEnv(2)
    env.reset(seed=0)
    seen = []
    with env.world.guard:  # another thread is inside step()

        def other():
            try:
                env.step(np.zeros((2, 2)))
            except RuntimeError as exc:
                seen.append(str(exc))

        t = threading.Thread(target=other)
        t.start()
        t.join()
    assert seen and "two threads" in seen[0]
    env.step(np.zeros((2, 2)))  # free again afterwards


def test_one_uncompiled_filter_shared_by_threads(paper_index):
    filt = AdaptedSSA(paper_index)
    rng = np.random.default_rng(4)
    scenes = [random_scene(rng, int(rng.integers(0, 5)), 0.1) for _ in range(400)]
    refs = [rng.uniform(-0.04, 0.04, 2) for _ in scenes]
    serial = [filt(x, o, u).u for (x, o), u in zip(scenes, refs, strict=True)]
    out = {}

    def work(tid, order):
        out[tid] = {i: filt(*scenes[i], refs[i]).u for i in order}

    orders = [range(len(scenes)), range(len(scenes) - 1, -1, -1)]
    run_threads([lambda t=t, o=o: work(t, o) for t, o in enumerate(orders)])
    for res in out.values():
        for i, u in res.items():
            np.testing.assert_array_equal(u, serial[i])
