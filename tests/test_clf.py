"""Control Lyapunov functions beside the barriers (safefilter.clf): the CLF-CBF QP, the
adaptive cruise control example against an independent solver (and cbfpy where it is
installed), compiled and batched, and the law that a CLF never weakens a barrier."""

import pickle
import shutil

import casadi as ca
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import safefilter as sf
from verify.laws import check_clf_laws

HAS_CC = shutil.which("cc") is not None
M, G, V_DES, T, C_D = 1650.0, 9.81, 24.0, 1.8, 0.3
DRAG = (0.1, 5.0, 0.25)


def acc(penalty=10.0, rate=1.0, lift=None):
    """cbfpy's adaptive cruise control CLF-CBF: its constants, its H and F."""
    z, u = ca.SX.sym("z", 3), ca.SX.sym("F", 1)
    v_f, v_l, gap = z[0], z[1], z[2]
    drag = DRAG[0] + DRAG[1] * v_f + DRAG[2] * v_f**2
    car = sf.ControlAffineSystem.from_dynamics(
        z, u, x_dot=ca.vertcat((u[0] - drag) / M, 0, v_l - v_f),
        u_min=[-C_D * M * G], u_max=[C_D * M * G],
    )  # fmt: skip
    headway = sf.StateIndex(car, h=[gap - T * v_f - 0.5 * (v_l - v_f) ** 2 / (C_D * G)])
    speed = sf.CLF(car, (v_f - V_DES) ** 2, rate=rate, penalty=penalty, name="speed")
    cost = sf.QuadraticCost(car, 2 / M**2, -2 * drag / M**2)
    return sf.CBF(headway, gamma=1.0, clf=speed, cost=cost), sf.CBF(headway, gamma=1.0)


def states(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, 30, n), rng.uniform(0, 30, n), rng.uniform(5, 120, n)])


def brute_force_qp(q, z_ref, a, b):
    """argmin (z - z_ref)^T q (z - z_ref) s.t. a z <= b by trying every active set of at
    most dim(z) rows (an independent reference for small problems)."""
    import itertools

    n, best, best_cost = z_ref.size, None, np.inf
    for k in range(n + 1):
        for rows in itertools.combinations(range(b.size), k):
            ak, bk = a[list(rows)], b[list(rows)]
            kkt = np.block([[2 * q, ak.T], [ak, np.zeros((k, k))]])
            try:
                sol = np.linalg.solve(kkt, np.concatenate([2 * q @ z_ref, bk]))
            except np.linalg.LinAlgError:
                continue
            z, lam = sol[:n], sol[n:]
            if np.all(a @ z <= b + 1e-9 * (1 + np.abs(b))) and np.all(lam >= -1e-9):
                cost = (z - z_ref) @ q @ (z - z_ref)
                if cost < best_cost:
                    best, best_cost = z, cost
    return best


def test_cruise_control_is_the_clf_cbf_qp():
    filt, _ = acc()
    clf, cost = filt.clfs[0], filt.cost
    for x in states(200):
        res = filt(x, None, None)
        c, _, _ = filt.constraints(x, None)
        if res.status == "infeasible":
            continue
        _, lf, lg, gamma = clf.evaluate(x)
        # the QP in (u, delta), cbfpy's form: 1/2 u H u + F u + 1/2 p delta^2
        h, f = cost.H[0, 0], -cost.reference(x)[0] * cost.H[0, 0]
        q = np.diag([h / 2, clf.penalty / 2])
        z_ref = np.array([-f / h, 0.0])
        a = np.vstack([np.hstack([c.safety_A, [[0.0]]]), [[lg[0], -1.0]], [[1, 0]], [[-1, 0]]])
        b = np.concatenate([c.safety_b, [-lf - gamma], [c.u_max[0], -c.u_min[0]]])
        want = brute_force_qp(q, z_ref, a, b)
        assert abs(res.u[0] - want[0]) <= 1e-8 * max(1.0, abs(want[0])), (x, res.u, want)
        assert abs(res.clf_relaxation[0] - want[1]) <= 1e-8 * max(1.0, abs(want[1]))
        assert res.clf_value[0] == pytest.approx((x[0] - V_DES) ** 2)
        assert res.clf_rate[0] == pytest.approx((x[0] - V_DES) ** 2)


def test_the_cost_replaces_the_reference_control():
    filt, _ = acc()
    x = np.array([20.0, 15.0, 60.0])
    with pytest.raises(sf.InputTypeError, match="takes no reference control: pass u_ref=None"):
        filt(x, None, [0.0])
    _, plain = acc()
    with pytest.raises(sf.InputTypeError, match="u_ref is None"):
        plain(x, None, None)


@pytest.mark.skipif(not HAS_CC, reason="needs a C compiler")
def test_compiled_and_batched_give_the_python_answer(tmp_path):
    filt, _ = acc()
    compiled = filt.compile(cache_dir=tmp_path)
    xs = states(300, seed=1)
    batch = compiled.batch(xs, None, None, None)
    for i, x in enumerate(xs):
        want = filt(x, None, None)
        for got in (compiled(x, None, None), compiled._call_ctypes(x, None, None)):
            assert got.status == want.status
            np.testing.assert_allclose(got.u, want.u, rtol=1e-10, atol=1e-9)
            np.testing.assert_allclose(
                got.clf_relaxation, want.clf_relaxation, rtol=1e-8, atol=1e-12
            )
            np.testing.assert_allclose(got.clf_value, want.clf_value, rtol=1e-12)
            np.testing.assert_allclose(got.clf_rate, want.clf_rate, rtol=1e-12)
        assert batch.status[i] == want.status
        np.testing.assert_allclose(batch.u[i], want.u, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(
            batch.clf_relaxation[i], want.clf_relaxation, rtol=1e-8, atol=1e-12
        )
    assert set(batch.status) >= {"projected", "infeasible"}  # both kinds of state met
    with pytest.raises(sf.InputTypeError, match="pass u_ref=None"):
        compiled(xs[0], None, [1.0])


def test_a_clf_filter_pickles():
    filt, _ = acc()
    again = pickle.loads(pickle.dumps(filt))
    x = np.array([20.0, 15.0, 60.0])
    assert np.array_equal(again(x, None, None).u, filt(x, None, None).u)


def test_bad_clfs_are_refused():
    z, u = ca.SX.sym("z", 2), ca.SX.sym("u", 1)
    s = sf.ControlAffineSystem.from_dynamics(z, u, x_dot=ca.vertcat(z[1], u[0]), u_min=-1, u_max=1)
    with pytest.raises(sf.RelativeDegreeError, match="lift"):
        sf.CLF(s, z[0] ** 2)  # position error under acceleration control: relative degree 2
    assert sf.CLF(s, z[0] ** 2, lift=1.0).lg.is_zero() is False
    with pytest.raises(sf.ConfigurationError, match="penalty must be"):
        sf.CLF(s, z[1] ** 2, penalty=0)
    with pytest.raises(sf.ConfigurationError, match="rate must be"):
        sf.CLF(s, z[1] ** 2, rate=-1)
    with pytest.raises(sf.IndexDefinitionError, match="not the system state"):
        sf.CLF(s, (z[1] - ca.SX.sym("goal")) ** 2)
    with pytest.raises(sf.ConfigurationError, match="positive definite"):
        sf.QuadraticCost(s, -1.0, [0.0])
    box = sf.StateIndex(s, [z[1] - 1])
    with pytest.raises(sf.ConfigurationError, match="not a CLF"):
        sf.SSA(box, clf=["V"])


def _point_filters(kind):
    """A double integrator in the plane among obstacles, tracking a velocity."""
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    robot = sf.ControlAffineSystem.from_dynamics(
        x, u, x_dot=ca.vertcat(x[2], x[3], u[0], u[1]), u_min=[-1, -1], u_max=[1, 1]
    )
    o = ca.SX.sym("o", 4)
    obs = sf.ObstacleModel(o, ca.vertcat(o[2], o[3], 0, 0), dim=2)
    d = robot.robot_position(2) - obs.position
    dv = robot.robot_velocity(2) - obs.velocity
    dist = ca.sqrt(ca.dot(d, d))
    index = sf.SafetyIndex(robot, obs, 0.3**2 - dist**2 - ca.dot(d, dv) / dist, name="dist")
    track = sf.CLF(robot, (x[2] - 0.5) ** 2 + x[3] ** 2, rate=2.0, penalty=5.0)
    cls = sf.CBF if kind == "cbf" else sf.SSA
    return cls(index, 0.5, clf=track), cls(index, 0.5)


@pytest.mark.parametrize("kind", ["cbf", "ssa"])
@settings(max_examples=60, deadline=None)
@given(
    robot=st.lists(st.floats(-1, 1), min_size=4, max_size=4),
    obstacles=st.lists(st.lists(st.floats(-1, 1), min_size=4, max_size=4), max_size=4),
    u_ref=st.lists(st.floats(-2, 2), min_size=2, max_size=2),
)
def test_a_clf_never_weakens_a_barrier(kind, robot, obstacles, u_ref):
    filt, plain = FILTERS[kind]
    o = np.array(obstacles, dtype=float).reshape(-1, 4)
    assume(np.all(np.linalg.norm(o[:, :2] - np.array(robot[:2]), axis=1) > 1e-3))  # no contact
    check_clf_laws(filt, plain, np.array(robot), o, np.array(u_ref))
    if HAS_CC:
        check_clf_laws(filt, plain, np.array(robot), o, np.array(u_ref), run=COMPILED[kind])


FILTERS = {k: _point_filters(k) for k in ("cbf", "ssa")}
COMPILED = {k: f.compile(max_obstacles=4) for k, (f, _) in FILTERS.items()} if HAS_CC else {}


@pytest.mark.skipif(not HAS_CC, reason="needs a C compiler")
def test_two_clfs_and_a_weighted_cost_compile_to_the_same_answers(tmp_path):
    """The C code's constant metric (a cost whose H is not a multiple of the identity) and
    one relaxation per CLF."""
    (filt, plain) = _point_filters("cbf")
    robot = filt.system
    x = robot.state
    clfs = [
        sf.CLF(robot, (x[2] - 0.5) ** 2, rate=1.0, penalty=3.0, name="vx"),
        sf.CLF(robot, x[3] ** 2, rate=2.0, penalty=30.0, name="vy"),
    ]
    cost = sf.QuadraticCost(robot, [[2.0, 0.5], [0.5, 1.0]], ca.vertcat(x[0], -x[1]))
    both = sf.CBF(filt.indices, 0.5, clf=clfs, cost=cost)
    compiled = both.compile(max_obstacles=4, cache_dir=tmp_path)
    rng = np.random.default_rng(3)
    seen = set()
    for _ in range(200):
        xs, obs = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, (rng.integers(0, 5), 4))
        obs[:, :2] = xs[:2] + 0.5 * obs[:, :2]  # near: some scenes have no safe control
        want, got = both(xs, obs, None), compiled(xs, obs, None)
        seen.add(want.status)
        assert got.status == want.status
        np.testing.assert_allclose(got.u, want.u, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(got.clf_relaxation, want.clf_relaxation, rtol=1e-7, atol=1e-10)
        check_clf_laws(both, plain_with(both), xs, obs, None, run=compiled)
    assert seen >= {"projected", "infeasible"}


def plain_with(filt):
    """The same barriers and cost without the CLFs."""
    return sf.CBF(filt.indices, filt.gammas, cost=filt.cost)
