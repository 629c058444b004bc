"""Filters over several indices: state indices, relative degree two, no obstacles."""

import pickle

import casadi as ca
import numpy as np
import pytest

from safefilter import (
    CBF,
    SSA,
    AdaptedSSA,
    ConfigurationError,
    ControlAffineSystem,
    IndexDefinitionError,
    InputShapeError,
    LinearCBF,
    ObstacleModel,
    ProbabilisticShield,
    RelativeDegreeError,
    SafetyIndex,
    StateIndex,
    UndefinedIndexError,
)
from verify.laws import check_laws


@pytest.fixture(scope="module")
def arm():
    q, u = ca.SX.sym("q", 3), ca.SX.sym("u", 3)
    return ControlAffineSystem.from_dynamics(q, u, x_dot=u, u_min=-2.0, u_max=2.0)


@pytest.fixture(scope="module")
def joints(arm):
    return StateIndex.box(arm, arm.state, -1.2, 1.2, name="joints")


@pytest.fixture(scope="module")
def mixed(paper_system, paper_index):
    """The paper's index plus a 6-row box: position (relative degree two, lifted) and vx."""
    x = paper_system.state
    box = StateIndex.box(
        paper_system, ca.vertcat(x[0], x[1], x[2]), [-1, -1, -0.015], [1, 1, 0.015],
        lift=[2.0, 2.0, None, 2.0, 2.0, None], name="box",
    )  # fmt: skip
    return paper_index, box


def scene(rng, k):
    x = np.r_[rng.uniform(-1.1, 1.1, 2), rng.uniform(-0.02, 0.02, 2)]
    obs = np.c_[x[:2] + rng.uniform(-0.3, 0.3, (k, 2)), rng.uniform(-0.015, 0.015, (k, 2))]
    return x, obs, rng.uniform(-0.03, 0.03, 2)


def test_state_index_rows_and_derivatives(arm, joints):
    assert joints.n_rows == 6 and not joints.per_obstacle
    phi, lf, lg = joints.evaluate(np.array([0.5, -1.0, 0.0]))
    np.testing.assert_allclose(phi, [0.5 - 1.2, -2.2, -1.2, -1.7, -0.2, -1.2])
    np.testing.assert_array_equal(lf, np.zeros(6))
    np.testing.assert_array_equal(lg, np.vstack([np.eye(3), -np.eye(3)]))


def test_joint_limits_filter_needs_no_obstacles(joints):
    f = CBF(joints, gamma=1.0)
    q = np.array([1.1, 0.0, -1.15])
    r = f(q, None, np.array([2.0, 0.3, -2.0]))
    # rows q_0 - 1.2: u_0 <= -(q_0 - 1.2) = 0.1; -1.2 - q_2: -u_2 <= -(-1.2 - q_2) = 0.05
    np.testing.assert_allclose(r.u, [0.1, 0.3, -0.05], atol=1e-12)
    assert r.status == "projected"
    assert [(a.name, a.row, a.obstacle) for a in r.active_rows] == [
        ("joints", i, None) for i in range(6)
    ]
    assert f(q, [], np.zeros(3)).status == "passthrough"
    with pytest.raises(InputShapeError, match="no per-obstacle index"):
        f(q, np.zeros((1, 4)), np.zeros(3))


def test_lifted_row_is_phi_plus_k_phi_dot(paper_system):
    x = paper_system.state
    box = StateIndex(paper_system, [x[0] - 1.0], lift=2.5)
    state = np.array([0.9, 0.3, 0.01, 0.0])
    phi, lf, lg = box.evaluate(state)
    assert phi[0] == pytest.approx(0.9 - 1.0 + 2.5 * 0.01)  # phi + k v
    assert lf[0] == pytest.approx(0.01)  # d/dt (p + k v) without u
    np.testing.assert_allclose(lg, [[2.5, 0.0]])  # k on the acceleration


def test_relative_degree_errors_say_what_to_do(paper_system, arm):
    x = paper_system.state
    with pytest.raises(RelativeDegreeError, match="lift=k"):
        StateIndex(paper_system, [x[0] - 1.0])
    with pytest.raises(RelativeDegreeError, match="relative degree one"):
        StateIndex(paper_system, [x[2] - 0.02], lift=1.0)
    with pytest.raises(RelativeDegreeError, match="relative degree above two"):
        s, u = ca.SX.sym("s", 3), ca.SX.sym("u", 1)
        chain = ControlAffineSystem.from_dynamics(
            s, u, x_dot=ca.vertcat(s[1], s[2], u), u_min=-1.0, u_max=1.0
        )
        StateIndex(chain, [s[0]], lift=1.0)
    obstacle = ObstacleModel.constant_velocity(dim=2)
    d = ca.norm_2(x[:2] - obstacle.state[:2])
    with pytest.raises(RelativeDegreeError, match="lift=k"):
        SafetyIndex(paper_system, obstacle, 0.12 - d)
    lifted = SafetyIndex(paper_system, obstacle, 0.12 - d, lift=1.0)
    assert lifted.lift == 1.0 and not lifted.lg.is_zero()


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda s: StateIndex(s, []), "no rows"),
        (lambda s: StateIndex(s, [s.state[2], ca.vertcat(s.state[3], s.state[2])]), "scalar"),
        (lambda s: StateIndex(s, [ca.SX.sym("p") * s.state[2]]), "not the system state"),
        (lambda s: StateIndex(s, [ca.SX(1.0) + 0 * s.state[2]]), "does not depend"),
        (lambda s: StateIndex(s, [s.state[2]], lift=-1.0), "positive"),
        (lambda s: StateIndex(s, [s.state[2], s.state[3]], lift=[None]), "2 rows"),
        (lambda s: StateIndex.box(s, s.state[2:], 1.0, -1.0), "lower <= upper"),
    ],
)
def test_bad_state_indices_are_refused_clearly(paper_system, make, match):
    with pytest.raises((IndexDefinitionError, ConfigurationError), match=match):
        make(paper_system)


def test_bad_index_lists_are_refused_clearly(paper_system, paper_index, arm, joints):
    with pytest.raises(ConfigurationError, match="empty list"):
        CBF([])
    with pytest.raises(ConfigurationError, match="not a SafetyIndex"):
        SSA([paper_index, "box"])
    with pytest.raises(ConfigurationError, match="another system"):
        CBF([paper_index, joints])
    with pytest.raises(ConfigurationError, match="twice"):
        CBF([joints, joints])
    with pytest.raises(ConfigurationError, match="2 entries for 1 indices"):
        CBF(joints, gamma=[1.0, 2.0])
    with pytest.raises(ConfigurationError, match="eta must be positive"):
        SSA(joints, eta=[0.0])
    with pytest.raises(ConfigurationError, match="AdaptedSSA"):
        AdaptedSSA(joints)
    box = StateIndex(paper_system, [paper_system.state[2] - 0.01])
    with pytest.raises(ConfigurationError, match="per-obstacle indices only"):
        ProbabilisticShield([paper_index, box])


def test_rows_gains_and_labels_of_a_mixed_filter(mixed):
    index, box = mixed
    f = CBF([index, box], gamma=[0.5, 3.0])
    rng = np.random.default_rng(1)
    x, obs, u_ref = scene(rng, 3)
    c, phi, active = f.constraints(x, obs)
    p, lf, lg = index.evaluate(x, obs)
    bp, blf, blg = box.evaluate(x)
    np.testing.assert_array_equal(phi, np.r_[p, bp])
    np.testing.assert_array_equal(c.safety_b, np.r_[-lf - 0.5 * p, -blf - 3.0 * bp])
    np.testing.assert_array_equal(c.safety_A, np.vstack([lg, blg]))
    labels = f(x, obs, u_ref).row_labels
    assert labels[:3] == tuple(("phi", 0, 0, j) for j in range(3))
    assert labels[3:] == tuple(("box", 1, i, None) for i in range(6))
    s = SSA([box, index], eta=0.5)  # the per-obstacle rows still come first
    assert s(x, obs, u_ref).row_labels[0] == ("phi", 1, 0, 0)


@pytest.mark.parametrize("kind", ["ssa", "cbf", "adapted", "linear"])
def test_mixed_filters_obey_the_laws_and_compile_to_the_same_answers(
    kind, mixed, paper_system, obstacle
):
    index, box = mixed
    f = {
        "ssa": lambda: SSA([index, box], eta=[0.5, 1.0]),
        "cbf": lambda: CBF([index, box], gamma=0.5),
        "adapted": lambda: AdaptedSSA([index, box]),
        "linear": lambda: LinearCBF(paper_system, obstacle, also=box, gamma=[0.5, 2.0]),
    }[kind]()
    fast = f.compile(max_obstacles=4)
    rng = np.random.default_rng(7)
    xs, os_, ms, us, singles = [], [], [], [], []
    statuses = set()
    for _ in range(150):
        k = int(rng.integers(0, 5))
        x, obs, u_ref = scene(rng, k)
        r, rc = f(x, obs, u_ref), fast(x, obs, u_ref)
        statuses.add(r.status)
        c, _, _ = f.constraints(x, obs)
        check_laws(f.metric(x, obs), u_ref, c, r)
        assert rc.status == r.status
        np.testing.assert_allclose(rc.u, r.u, atol=1e-12)
        np.testing.assert_array_equal(rc.phi, r.phi)
        np.testing.assert_array_equal(rc.active, r.active)
        assert rc.row_labels == r.row_labels
        slots = np.zeros((4, 4))
        slots[:k] = obs
        xs.append(x), os_.append(slots), ms.append(np.arange(4) < k), us.append(u_ref)
        singles.append(rc)
    assert {"passthrough", "projected"} <= statuses
    b = fast.batch(np.array(xs), np.array(os_), np.array(ms, float), np.array(us))
    for i, rc in enumerate(singles):
        np.testing.assert_array_equal(b.u[i], rc.u)
        assert b.status[i] == rc.status
        k = int(ms[i].sum())
        np.testing.assert_array_equal(b.phi[i][np.r_[np.arange(k), 4 + np.arange(6)]], rc.phi)


def test_state_only_filter_compiles_batches_and_pickles(joints):
    f = SSA(joints, eta=1.0)
    fast = f.compile()
    rng = np.random.default_rng(3)
    q, u = rng.uniform(-1.3, 1.3, (200, 3)), rng.uniform(-2.5, 2.5, (200, 3))
    b = fast.batch(q, None, None, u)
    for i in range(200):
        r = f(q[i], None, u[i])
        assert fast(q[i], None, u[i]).status == r.status == b.status[i]
        np.testing.assert_allclose(b.u[i], r.u, atol=1e-12)
    with pytest.raises(InputShapeError, match="obstacles=None"):
        fast.batch(q, np.zeros((200, 8, 0)), np.zeros((200, 8)), u)
    again = pickle.loads(pickle.dumps(fast))
    np.testing.assert_array_equal(again(q[0], None, u[0]).u, fast(q[0], None, u[0]).u)
    plain = pickle.loads(pickle.dumps(f))
    np.testing.assert_array_equal(plain(q[1], None, u[1]).u, f(q[1], None, u[1]).u)


def test_undefined_state_row_names_index_and_row(paper_system, paper_index):
    x = paper_system.state
    weird = StateIndex(paper_system, [x[2] - 0.01, 1.0 / x[3]], name="weird")
    f = CBF([paper_index, weird])
    state = np.array([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(UndefinedIndexError, match="'weird' row 1"):
        f(state, np.zeros((0, 4)), np.zeros(2))
    with pytest.raises(UndefinedIndexError, match="'weird' row 1"):
        f.compile(max_obstacles=2)(state, np.zeros((0, 4)), np.zeros(2))
    with pytest.raises(UndefinedIndexError, match="index 'phi', obstacle slot 0"):
        f.compile(max_obstacles=2)(np.zeros(4), np.zeros((1, 4)), np.zeros(2))


def test_state_index_claims_are_certified_per_row(joints, paper_system):
    from verify import certify

    proved = certify(joints, ([-1.5] * 3, [1.5] * 3), None, eta=1.0, max_boxes=10_000)
    assert proved.status == "proved"
    # a speed cap that braking 0.04 cannot hold at eta = 10 from far above it
    x = paper_system.state
    cap = StateIndex(paper_system, [x[2] - 0.01])
    refuted = certify(cap, ([-1, -1, -0.1, -0.1], [1, 1, 0.1, 0.1]), None, eta=10.0)
    assert refuted.status == "refuted"
    (xc, oc) = refuted.counterexample
    assert oc.size == 0 and 10.0 * (xc[2] - 0.01) > 0.04 - 1e-12
    with pytest.raises(ValueError, match="o_box=None"):
        certify(cap, ([-1] * 4, [1] * 4), ([0], [1]), eta=1.0)
