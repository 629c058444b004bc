"""The compiled filter agrees with the uncompiled one; the cache is content-addressed
and verified; bad calls give clear errors."""

import shutil

import numpy as np
import pytest
from conftest import random_scene

from safefilter import (
    CBF,
    SSA,
    AdaptedSSA,
    CodegenError,
    FilterResult,
    InputShapeError,
    LinearCBF,
    NonFiniteInputError,
    ProbabilisticShield,
    UndefinedIndexError,
)
from safefilter.codegen import build_library, generate_source

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
SLOTS = 8


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sfcache")


@pytest.fixture(scope="module", params=["ssa", "adapted", "cbf", "linear_cbf"])
def pair(request, paper_system, obstacle, paper_index, cache):
    filt = {
        "ssa": lambda: SSA(paper_index, eta=0.5),
        "adapted": lambda: AdaptedSSA(paper_index, eta=0.5),
        "cbf": lambda: CBF(paper_index, gamma=0.5),
        "linear_cbf": lambda: LinearCBF(paper_system, obstacle),
    }[request.param]()
    return filt, filt.compile(max_obstacles=SLOTS, cache_dir=cache)


def scenes(n, seed):
    """Random scenes; a third are crowded (closer, faster obstacles) to force infeasibility."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        k = int(rng.integers(0, SLOTS + 1))
        x, obs = random_scene(rng, k, spread=0.07 if i % 3 == 0 else 0.15)
        if i % 3 == 0:
            obs[:, 2:] = 0.02 * np.sign(x[:2] - obs[:, :2]) * rng.uniform(0.5, 1, (k, 2))
        yield x, obs, rng.uniform(-0.005, 0.005, 2)


@pytest.mark.slow
def test_compiled_agrees_with_uncompiled(pair):
    filt, fast = pair
    counts = {"passthrough": 0, "projected": 0, "infeasible": 0}
    for x, obs, u_ref in scenes(3000, seed=1):
        slow, quick = filt(x, obs, u_ref), fast(x, obs, u_ref)
        counts[slow.status] += 1
        assert quick.status == slow.status
        np.testing.assert_allclose(quick.u, slow.u, rtol=0, atol=1e-9)
        assert quick.slack == pytest.approx(slow.slack, rel=1e-7, abs=1e-12)
        np.testing.assert_allclose(quick.phi, slow.phi, rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(quick.active, slow.active)
    assert min(counts.values()) >= 30, counts


def test_batch_equals_single_calls(pair):
    filt, fast = pair
    problems = list(scenes(500, seed=2))
    n = len(problems)
    x = np.array([p[0] for p in problems])
    o = np.zeros((n, SLOTS, 4))
    mask = np.zeros((n, SLOTS))
    for i, (_, obs, _) in enumerate(problems):
        o[i, : len(obs)] = obs
        o[i, len(obs) :] = np.nan  # unused slots are never read
        mask[i, : len(obs)] = 1
    u_ref = np.array([p[2] for p in problems])
    res = fast.batch(x, o, mask, u_ref)
    for i, (xi, obs, ui) in enumerate(problems):
        one = fast(xi, obs, ui)
        np.testing.assert_array_equal(res.u[i], one.u)
        assert res.status[i] == one.status and res.slack[i] == one.slack
        np.testing.assert_array_equal(res.active[i, : len(obs)], one.active)
        assert not res.active[i, len(obs) :].any()


def test_second_compile_loads_from_cache(paper_index, tmp_path):
    first = SSA(paper_index).compile(4, cache_dir=tmp_path)
    again = SSA(paper_index).compile(4, cache_dir=tmp_path)
    other = SSA(paper_index, eta=0.25).compile(4, cache_dir=tmp_path)
    assert not first.cache_hit and again.cache_hit and not other.cache_hit
    assert again.library_path == first.library_path != other.library_path


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_corrupt_cache_is_rebuilt_not_loaded(paper_index, tmp_path, damage, caplog):
    # built, not loaded: damaging a library this process has mapped would crash it
    source = generate_source(SSA(paper_index), 3)
    path, hit = build_library(source, tmp_path)
    assert not hit
    data = path.read_bytes()
    path.write_bytes(
        data[: len(data) // 2]
        if damage == "truncate"
        else data[:1000] + bytes([data[1000] ^ 0xFF]) + data[1001:]
    )
    rebuilt, hit = build_library(source, tmp_path)
    assert not hit and rebuilt == path
    assert rebuilt.read_bytes() == data
    assert "checksum" in caplog.text
    assert build_library(source, tmp_path) == (path, True)


def test_no_compiler_is_a_codegen_error(paper_index, tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(CodegenError, match="uncompiled filter"):
        SSA(paper_index).compile(2, cache_dir=tmp_path)


def test_too_many_obstacles_names_both_numbers(pair):
    _, fast = pair
    obs = np.tile([0.3, 0.3, 0.0, 0.0], (SLOTS + 1, 1))
    with pytest.raises(InputShapeError, match=rf"{SLOTS + 1} obstacles.*max_obstacles={SLOTS}"):
        fast(np.zeros(4), obs, np.zeros(2))


def test_compiled_bad_input_errors(paper_index, cache):
    fast = SSA(paper_index).compile(SLOTS, cache_dir=cache)
    with pytest.raises(InputShapeError, match="x must have shape"):
        fast(np.zeros(3), np.zeros((0, 4)), np.zeros(2))
    with pytest.raises(NonFiniteInputError, match="u_ref"):
        fast(np.zeros(4), np.zeros((0, 4)), [np.nan, 0])
    with pytest.raises(UndefinedIndexError, match="d = 0"):
        fast(np.zeros(4), np.zeros((1, 4)), np.zeros(2))
    with pytest.raises(InputShapeError, match="mask"):
        fast.batch(
            np.zeros((2, 4)), np.zeros((2, SLOTS, 4)), np.zeros((3, SLOTS)), np.zeros((2, 2))
        )
    with pytest.raises(UndefinedIndexError, match="batch problem 1"):
        mask = np.zeros((2, SLOTS))
        mask[1, 0] = 1
        fast.batch(np.zeros((2, 4)), np.zeros((2, SLOTS, 4)), mask, np.zeros((2, 2)))


def test_shield_does_not_compile(paper_index):
    with pytest.raises(CodegenError, match="uncompiled"):
        ProbabilisticShield(paper_index).compile(4)


def test_two_compiled_copies_do_not_share_buffers(paper_index, cache):
    a = SSA(paper_index).compile(SLOTS, cache_dir=cache)
    b = SSA(paper_index).compile(SLOTS, cache_dir=cache)
    assert a.library_path == b.library_path
    x = np.array([0.0, 0.0, 0.0, 0.01])
    near, far = np.array([[0.0, 0.12, 0.0, -0.005]]), np.array([[0.5, 0.5, 0.0, 0.0]])
    ra = a(x, near, [0.0, 0.005])
    rb = b(x, far, [0.0, 0.005])
    assert ra.status == "projected" and rb.status == "passthrough"
    assert a(x, near, [0.0, 0.005]).u.tolist() == ra.u.tolist()


def test_cpython_call_and_ctypes_call_agree(paper_index, tmp_path, monkeypatch):
    """The fast entry point (a CPython extension in the same library) and the ctypes path
    give identical results; without the extension (no headers) ctypes alone serves."""
    from safefilter.codegen import extension_flags

    fast = SSA(paper_index).compile(6, cache_dir=tmp_path)
    assert (fast._solve is not None) == bool(extension_flags())
    monkeypatch.setenv("SAFEFILTER_NO_EXTENSION", "1")
    plain = SSA(paper_index).compile(6, cache_dir=tmp_path)
    assert plain._solve is None and plain.library_path != fast.library_path
    rng = np.random.default_rng(4)
    for _ in range(200):
        x = np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.02, 0.02, 2)]
        k = int(rng.integers(0, 7))
        obs = np.c_[x[:2] + rng.uniform(-0.15, 0.15, (k, 2)), rng.uniform(-0.01, 0.01, (k, 2))]
        u_ref = rng.uniform(-0.04, 0.04, 2)
        a, b = fast(x, obs, u_ref), plain(x, obs, u_ref)
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.phi, b.phi)
        np.testing.assert_array_equal(a.active, b.active)
        assert (a.status, a.slack) == (b.status, b.slack)
        assert not (a.u.flags.writeable or a.phi.flags.writeable or a.active.flags.writeable)
        assert isinstance(a, FilterResult) and a.solve_time > 0
    # what the fast path does not take goes the long way, with the same answer
    x, obs, u_ref = np.zeros(4), np.array([[0.1, 0.0, 0.0, 0.0]]), np.array([0.04, 0.0])
    want = plain(x, obs, u_ref)
    other_forms = [
        (list(x), obs, u_ref),
        (x, obs.astype(np.float32), u_ref),
        (x, np.r_[obs, obs][::2], u_ref),  # not contiguous
        (x, obs, np.array([0.04, 0.0, 0.0])[:2]),
    ]
    for args in other_forms:
        got = fast(*args)
        assert got.status == want.status and got.u[0] == pytest.approx(want.u[0])
    with pytest.raises(NonFiniteInputError):
        fast(np.r_[np.nan, x[1:]], obs, u_ref)


def test_control_returns_the_calls_control_and_status(pair):
    """``control`` (u and the status code alone) gives the call's u and status, on the
    fast path and on the long one (lists, which only the long way takes), and the
    call's errors."""
    _, fast = pair
    rng = np.random.default_rng(7)
    codes = set()
    for _ in range(200):
        x, obs = random_scene(rng, int(rng.integers(0, SLOTS + 1)), spread=0.1)
        u_ref = rng.uniform(-0.04, 0.04, 2)
        res = fast(x, obs, u_ref)
        u, code = fast.control(x, obs, u_ref)
        np.testing.assert_array_equal(u, res.u)
        assert ("passthrough", "projected", "infeasible")[code] == res.status
        codes.add(code)
        u2, code2 = fast.control(list(x), obs.tolist(), list(u_ref))  # the long way
        np.testing.assert_array_equal(u2, res.u)
        assert code2 == code
    assert codes >= {0, 1}
    with pytest.raises(InputShapeError):
        fast.control(np.zeros(3), np.zeros((0, 4)), np.zeros(2))


def test_control_of_a_clf_filter_with_a_cost():
    from examples.cruise_control import tracking

    fast = tracking().compile(1)
    rng = np.random.default_rng(8)
    for _ in range(50):
        z = np.array([rng.uniform(0, 30), rng.uniform(0, 30), rng.uniform(5, 150)])
        u, code = fast.control(z, None, None)
        res = fast(z, None, None)
        np.testing.assert_array_equal(u, res.u)
        assert ("passthrough", "projected", "infeasible")[code] == res.status
