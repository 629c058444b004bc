"""Every finite input gets the exact answer; every bad one a clear error naming it."""

import itertools
import re
import shutil
from fractions import Fraction

import gymnasium as gym
import numpy as np
import pytest

import envs
from safefilter import (
    CBF,
    SSA,
    AdaptedSSA,
    CodegenError,
    InputShapeError,
    InputTypeError,
    LinearCBF,
    UndefinedIndexError,
)

needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
X = np.array([0.0, 0.0, 0.0, 0.01])
SCALES = [10.0**e for e in range(0, 301, 7)] + [1.7976931348623157e308]
NO_OBSTACLES = np.zeros((0, 4))


@pytest.fixture(scope="module")
def filters(paper_system, obstacle, paper_index, tmp_path_factory):
    made = [SSA(paper_index), AdaptedSSA(paper_index), CBF(paper_index)]
    made.append(LinearCBF(paper_system, obstacle))
    if shutil.which("cc"):
        cache = tmp_path_factory.mktemp("inputs")
        made += [f.compile(4, cache_dir=cache) for f in made[:3]]
    return made


def test_huge_u_ref_without_obstacles_is_the_clip(filters):
    # U(x) at v = (0, 0.01): |u| <= 0.04 and |v + u| <= 0.02, i.e. u1 in [-0.02, 0.02],
    # u2 in [-0.03, 0.01]
    lo, hi = np.array([-0.02, -0.02 - 0.01]), np.array([0.02, 0.02 - 0.01])
    for filt, s, d in itertools.product(filters, SCALES, [(1, -1), (-1, 1), (1, 1), (1, 0)]):
        u_ref = s * np.array(d, dtype=float)
        res = filt(X, NO_OBSTACLES, u_ref)
        # to rounding (one ulp of the box): the error no longer grows with |u_ref|
        np.testing.assert_allclose(res.u, np.clip(u_ref, lo, hi), rtol=0, atol=1e-16)
        assert res.status == "projected"
    for filt in filters:  # one axis far, the other inside: still the exact clip
        res = filt(X, NO_OBSTACLES, [1e12, 0.003])
        np.testing.assert_allclose(res.u, [0.02, 0.003], rtol=0, atol=1e-16)


def base(filt):
    """The uncompiled filter behind a compiled one (or the filter itself)."""
    return filt.filter if hasattr(filt, "batch") else filt


def _exact_optimality(filt, x, obs, u_ref, u):
    """max over vertices v of U(x) ∩ safety rows of the cosine between (r - u) and (v - u)."""
    c, _, _ = base(filt).constraints(x, obs)
    a = np.vstack([c.safety_A, c.hard_A])
    b = np.concatenate([c.safety_b, c.hard_b])
    assert np.all(a @ u <= b + 1e-12), "not feasible"
    r = [Fraction(float(v)) for v in u_ref]
    uf = [Fraction(float(v)) for v in u]
    worst = -1.0
    for i, j in itertools.combinations(range(len(b)), 2):
        m = a[[i, j]]
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        v = np.linalg.solve(m, b[[i, j]])
        if not np.all(a @ v <= b + 1e-12) or np.allclose(v, u, rtol=0, atol=1e-15):
            continue
        vf = [Fraction(float(t)) for t in v]
        big = max(abs(ri - ui) for ri, ui in zip(r, uf, strict=True))
        w = [(ri - ui) / big for ri, ui in zip(r, uf, strict=True)]  # exact, entries <= 1
        dot = sum(wi * (vi - ui) for wi, ui, vi in zip(w, uf, vf, strict=True))
        n1 = float(sum(wi**2 for wi in w)) ** 0.5
        n2 = float(sum((vi - ui) ** 2 for vi, ui in zip(vf, uf, strict=True))) ** 0.5
        worst = max(worst, float(dot) / (n1 * n2))
    return worst


def test_huge_u_ref_with_obstacles_is_the_exact_projection(filters, paper_index):
    obs = np.array([[0.04, 0.10, -0.01, 0.0], [-0.05, 0.06, 0.0, -0.01]])
    rng = np.random.default_rng(0)
    euclidean = [f for f in filters if not isinstance(base(f), AdaptedSSA)]
    for s in SCALES[::3]:
        for d in [*rng.normal(size=(4, 2)), np.array([1.0, -1.0]), np.array([0.0, 1.0])]:
            u_ref = s * d / np.abs(d).max()
            want = None
            for filt in euclidean:
                res = filt(X, obs, u_ref)
                assert res.status in ("projected", "infeasible")
                if res.status == "projected":
                    assert _exact_optimality(filt, X, obs, u_ref, res.u) <= 1e-9
                if type(base(filt)) is SSA:
                    want = res.u if want is None else want
                    np.testing.assert_allclose(res.u, want, rtol=0, atol=1e-15)  # C == Python


def test_moderately_large_u_ref_is_accurate(paper_index):
    ssa = SSA(paper_index)
    for s in [1e2, 2e4, 1e6, 1e8, 1e12, 1e16]:
        res = ssa(X, NO_OBSTACLES, [s, -s])
        np.testing.assert_allclose(res.u, [0.02, -0.03], rtol=0, atol=1e-16)


def test_obstacle_arrays_of_size_zero(paper_index):
    ssa = SSA(paper_index)
    full = np.array([[0.04, 0.10, -0.01, 0.0]])
    assert ssa(X, full[:0], [0.0, 0.005]).status == "passthrough"  # (0, 4)
    assert ssa(X, [], [0.0, 0.005]).status == "passthrough"  # (0,)
    for bad in (full[:, 4:], np.zeros((0, 0)), np.zeros((0, 3)), np.zeros((2, 0))):
        with pytest.raises(InputShapeError, match=r"obstacles must have shape \(K, 4\)"):
            ssa(X, bad, [0.0, 0.005])


@needs_cc
def test_compiled_obstacle_arrays_of_size_zero(paper_index, tmp_path):
    fast = SSA(paper_index).compile(4, cache_dir=tmp_path)
    full = np.array([[0.04, 0.10, -0.01, 0.0]])
    assert fast(X, full[:0], [0.0, 0.005]).status == "passthrough"
    assert fast(X, [], [0.0, 0.005]).status == "passthrough"
    with pytest.raises(InputShapeError, match="obstacles must have shape"):
        fast(X, full[:, 4:], [0.0, 0.005])


@pytest.mark.parametrize("compiled", [False, True])
def test_overflowing_coordinates_say_so(paper_index, tmp_path, compiled):
    if compiled and shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    filt = SSA(paper_index)
    filt = filt.compile(2, cache_dir=tmp_path) if compiled else filt
    with pytest.raises(UndefinedIndexError, match="overflow") as info:
        filt(np.zeros(4), [[1e155, 0.0, 0.0, 0.0]], [0.0, 0.0])
    assert "d = 0" not in str(info.value) and "1e+155" in str(info.value)
    with pytest.raises(UndefinedIndexError, match=r"d = 0"):
        filt(np.zeros(4), [[0.0, 0.0, 0.0, 0.0]], [0.0, 0.0])


@pytest.mark.parametrize("compiled", [False, True])
def test_complex_and_non_numeric_inputs_are_refused(paper_index, tmp_path, compiled):
    if compiled and shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    filt = SSA(paper_index)
    filt = filt.compile(2, cache_dir=tmp_path) if compiled else filt
    obs = np.array([[0.04, 0.10, -0.01, 0.0]])
    with pytest.raises(InputTypeError, match="x is complex"):
        filt(X + 0j, obs, [0.0, 0.0])
    with pytest.raises(InputTypeError, match="obstacles is complex"):
        filt(X, obs + 1j, [0.0, 0.0])
    with pytest.raises(InputTypeError, match="u_ref is complex"):
        filt(X, obs, [0.0, 1j])
    with pytest.raises(InputTypeError, match="real numbers"):
        filt(X, obs, ["a", "b"])
    assert issubclass(InputTypeError, ValueError)
    if compiled:
        with pytest.raises(InputTypeError, match="u_ref is complex"):
            filt.batch(X[None], np.zeros((1, 2, 4)), np.zeros((1, 2)), np.zeros((1, 2)) + 0j)


@needs_cc
@pytest.mark.parametrize("bad", [True, False, 0, -3, 2.0, "8", np.bool_(True), 10**6])
def test_max_obstacles_must_be_a_positive_integer(paper_index, bad):
    message = "exceeds 1024" if bad == 10**6 else "max_obstacles must be a positive integer"
    with pytest.raises(CodegenError, match=message):
        SSA(paper_index).compile(bad)


@needs_cc
def test_numpy_integer_max_obstacles(paper_index, tmp_path):
    fast = SSA(paper_index).compile(np.int64(3), cache_dir=tmp_path)
    assert fast.max_obstacles == 3 and type(fast.max_obstacles) is int


def test_single_env_action_shapes_and_seeds():
    env = gym.make("ClusteredDynamic-v0")
    obs_np, _ = env.reset(seed=np.int64(5))
    obs_int, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs_np, obs_int)
    for bad in (np.zeros((1, 2)), np.zeros((2, 1)), np.zeros(3)):
        with pytest.raises(
            ValueError, match=rf"shape \(2,\); got shape {re.escape(str(bad.shape))}"
        ):
            env.step(bad)
    with pytest.raises(ValueError, match="real numbers"):
        env.step(np.array([1j, 0]))
    with pytest.raises(ValueError, match="entry 1 is nan"):
        env.step(np.array([0.0, np.nan]))
    with pytest.raises(TypeError, match="seed must be an integer"):
        env.reset(seed=1.5)


def test_vector_env_messages_and_seeds():
    env = envs.ClusteredDynamicVectorEnv(3)
    a, _ = env.reset(seed=np.int64(5))
    b, _ = env.reset(seed=5)
    np.testing.assert_array_equal(a, b)
    c, _ = env.reset(seed=[np.int64(5), 6, np.int32(7)])
    np.testing.assert_array_equal(a, c)
    u = np.zeros((3, 2))
    u[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"entry \(2, 1\) is nan"):
        env.step(u)
    with pytest.raises(ValueError, match=r"shape \(3, 2\); got shape \(2, 2\)"):
        env.step(np.zeros((2, 2)))


@needs_cc
def test_batch_solves_far_u_ref_exactly(paper_index, tmp_path):
    fast = SSA(paper_index).compile(8, cache_dir=tmp_path)
    x = np.tile(X, (3, 1))
    o, mask = np.zeros((3, 8, 4)), np.zeros((3, 8))
    u_ref = np.array([[1e300, -1e300], [0.0, 0.005], [1e9, 3e-3]])
    res = fast.batch(x, o, mask, u_ref)
    np.testing.assert_allclose(res.u, [[0.02, -0.03], [0.0, 0.005], [0.02, 0.003]], atol=1e-16)
    assert res.status.tolist() == ["projected", "passthrough", "projected"]


@pytest.mark.parametrize("compiled", [False, True])
def test_a_per_obstacle_filter_refuses_obstacles_none(paper_index, tmp_path, compiled):
    """None used to mean "no obstacles" and dropped the obstacle's row without a word
    (u = u_ref with an obstacle dead ahead); an empty (0, 4) array means none."""
    if compiled and shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    filt = SSA(paper_index)
    filt = filt.compile(4, cache_dir=tmp_path) if compiled else filt
    with pytest.raises(InputShapeError, match=r"obstacles is None.*np.zeros\(\(0, 4\)\)"):
        filt(X, None, [0.0, 0.005])
    assert filt(X, NO_OBSTACLES, [0.0, 0.005]).status == "passthrough"
    if compiled:
        with pytest.raises(InputShapeError, match="batch: obstacles is None"):
            filt.batch(X[None], None, None, np.zeros((1, 2)))


@needs_cc
def test_a_batch_nan_names_its_array_and_entry(paper_index, tmp_path):
    fast = SSA(paper_index).compile(4, cache_dir=tmp_path)
    x, u = np.zeros((3, 4)), np.zeros((3, 2))
    obs, mask = np.full((3, 4, 4), 0.1), np.zeros((3, 4))
    cases = [("x", (2, 1), r"batch problem 2: x\[1\] is nan"),
             ("u_ref", (1, 0), r"batch problem 1: u_ref\[0\] is inf"),
             ("obstacles", (0, 2, 3), r"batch problem 0: obstacles\[2, 3\] \(slot 2")]  # fmt: skip
    for name, where, message in cases:
        arrays = {"x": x.copy(), "u_ref": u.copy(), "obstacles": obs.copy()}
        arrays[name][where] = np.inf if name == "u_ref" else np.nan
        m = mask.copy()
        m[0, 2] = 1
        with pytest.raises(ValueError, match=message):
            fast.batch(arrays["x"], arrays["obstacles"], m, arrays["u_ref"])


def test_h_is_the_barrier_convention_beside_phi(paper_system, obstacle, paper_index):
    """cbfpy and most barrier texts write h >= 0 safe: h= is phi = -h, the same filter."""
    from safefilter import IndexDefinitionError, SafetyIndex, StateIndex

    by_h = SafetyIndex(paper_system, obstacle, h=-paper_index.base_phi)
    o = np.array([[0.04, 0.10, -0.01, 0.0]])
    a, b = SSA(paper_index)(X, o, [0.0, 0.005]), SSA(by_h)(X, o, [0.0, 0.005])
    assert a.status == b.status == "projected" and np.array_equal(a.u, b.u)
    v = paper_system.state
    wall = StateIndex(paper_system, h=[0.01 - v[3]])  # speed limit, as h >= 0
    assert SSA(wall)(X, None, [0.0, 0.005]).status == "projected"
    with pytest.raises(IndexDefinitionError, match="exactly one of them"):
        SafetyIndex(paper_system, obstacle, paper_index.base_phi, h=paper_index.base_phi)
    with pytest.raises(IndexDefinitionError, match="exactly one of them"):
        StateIndex(paper_system)


def test_relative_degree_three_is_named_on_the_first_error():
    import casadi as ca

    from safefilter import ControlAffineSystem, RelativeDegreeError, StateIndex

    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
    jerk = ControlAffineSystem.from_dynamics(
        x, u, x_dot=ca.vertcat(x[1], x[2], u), u_min=-1, u_max=1
    )
    with pytest.raises(RelativeDegreeError, match="relative degree above two") as err:
        StateIndex(jerk, [x[0] - 1])
    assert "cannot help" in str(err.value) and "Pass lift" not in str(err.value)
    with pytest.raises(RelativeDegreeError, match="Pass lift=k"):  # degree two: lift helps
        StateIndex(jerk, [x[1] - 1])


def test_a_bound_that_is_nan_or_infinite_on_the_wrong_side_is_refused():
    import casadi as ca

    from safefilter import ConfigurationError, ControlAffineSystem

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    for lo, hi in ((np.nan, 1.0), (np.inf, np.inf), (-1.0, -np.inf)):
        with pytest.raises(ConfigurationError, match="each finite or"):
            ControlAffineSystem.from_dynamics(x, u, x_dot=ca.vertcat(x[1], u), u_min=lo, u_max=hi)
