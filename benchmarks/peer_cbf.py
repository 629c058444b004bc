"""This toolkit's CBF filters against cbfpy's (JAX) on the three standard examples, and
its CLF-CBF against cbfpy's on adaptive cruise control.

For the joint limits, the 3-D point robot (moving obstacle + box) and adaptive cruise
control of ``examples/``, the same filter is built with cbfpy (hard-constrained QP,
qpax backend, the same control bounds, gains and relative-degree-two lift) and with this
toolkit, and both are run on the same random states and reference controls:

- the largest difference in ``u`` where cbfpy reports a solution and this toolkit's
  answer is not "infeasible" (cbfpy has no such status), absolute and relative to the
  control bound. qpax's own ``converged`` flag cannot be had below a tolerance of about
  1e-7 (it floors its slacks and multipliers at sqrt(eps) = 1.5e-8, so the complementarity
  residual stays above that), so qpax runs its iterations out (:data:`MAX_ITER`) at a
  tolerance it cannot meet, and "a solution" is one that is finite and meets every row of
  cbfpy's QP to :data:`FEAS_TOL` (relative to the row's size);
- the time per call: cbfpy jitted, single and ``vmap``-ped over the batch; ours compiled,
  single and ``batch``; medians of repeated runs, in one process.

The CLF-CBF row is cbfpy's adaptive cruise control example (its constants: the speed CLF
``(v_f - 24)^2`` at rate 1, relaxation penalty 10, ``H = 2 / m^2``, ``F = -2 F_r / m^2``)
with the barrier hard (``relax_qp=False``), against ``examples/cruise_control.tracking``.

cbfpy differentiates only the robot's state (the obstacle is an argument), so the point
robot's barrier is compared with ``robot_only=True``.

    python benchmarks/peer_cbf.py [--states 1000] [--repeats 5]

cbfpy is an optional extra (``pip install cbfpy``); without it this prints how to get it
and exits 0.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "True")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from examples import cruise_control, joint_limits, point_robot  # noqa: E402

SOLVER_TOL = 1e-12
"""Below what qpax can reach: it iterates MAX_ITER times (see the module docstring)."""
MAX_ITER = 60
FEAS_TOL = 1e-9


def cbfpy_available() -> bool:
    """Whether cbfpy (and JAX) import here."""
    try:
        import cbfpy  # noqa: F401
        import jax  # noqa: F401
    except ImportError:
        return False
    return True


def _configs():  # type: ignore[no-untyped-def]
    """The three filters as cbfpy configs (imported lazily: cbfpy is optional)."""
    import jax.numpy as jnp
    from cbfpy import CBFConfig

    class Joints(CBFConfig):
        def __init__(self) -> None:
            n = joint_limits.JOINTS
            super().__init__(
                n=n, m=n, u_min=-joint_limits.U_MAX * np.ones(n),
                u_max=joint_limits.U_MAX * np.ones(n), relax_qp=False, solver_tol=SOLVER_TOL,
            )  # fmt: skip

        def f(self, z):  # type: ignore[no-untyped-def]
            return jnp.zeros(joint_limits.JOINTS)

        def g(self, z):  # type: ignore[no-untyped-def]
            return jnp.eye(joint_limits.JOINTS)

        def h_1(self, z):  # type: ignore[no-untyped-def]
            bound = joint_limits.Q_LIMIT - joint_limits.PADDING
            return jnp.concatenate([bound - z, z + bound])

        def alpha(self, h):  # type: ignore[no-untyped-def]
            return joint_limits.GAMMA * h

    class Point(CBFConfig):
        def __init__(self) -> None:
            u = point_robot.U_MAX * np.ones(3)
            super().__init__(
                n=6, m=3, u_min=-u, u_max=u, relax_qp=False, solver_tol=SOLVER_TOL,
                init_args=(jnp.array(point_robot.OBSTACLE0[0]),),
            )  # fmt: skip

        def f(self, z, z_obs):  # type: ignore[no-untyped-def]
            return jnp.concatenate([z[3:], jnp.zeros(3)])

        def g(self, z, z_obs):  # type: ignore[no-untyped-def]
            return jnp.vstack([jnp.zeros((3, 3)), jnp.eye(3)])

        def h_1(self, z, z_obs):  # type: ignore[no-untyped-def]
            dp = z[:3] - z_obs[:3]
            d = jnp.linalg.norm(dp)
            closing = jnp.dot(z_obs[3:] - z[3:], dp) / d
            r = point_robot.RADII + point_robot.PADDING
            return jnp.array([d - point_robot.LOOKAHEAD * closing - r])

        def h_2(self, z, z_obs):  # type: ignore[no-untyped-def]
            return jnp.concatenate([point_robot.BOX - z[:3], z[:3] + point_robot.BOX])

        def alpha(self, h, z_obs):  # type: ignore[no-untyped-def]
            return point_robot.GAMMA * h

        def alpha_2(self, h2, z_obs):  # type: ignore[no-untyped-def]
            return h2 / point_robot.LIFT  # psi = h_dot + h / k

    class Cruise(CBFConfig):
        def __init__(self) -> None:
            g, m = cruise_control.G, cruise_control.MASS
            super().__init__(
                n=3, m=1, u_min=[-cruise_control.C_D * m * g], u_max=[cruise_control.C_A * m * g],
                relax_qp=False, solver_tol=SOLVER_TOL,
            )  # fmt: skip

        def f(self, z):  # type: ignore[no-untyped-def]
            v_f, v_l = z[0], z[1]
            return jnp.array([-cruise_control.drag(v_f) / cruise_control.MASS, 0.0, v_l - v_f])

        def g(self, z):  # type: ignore[no-untyped-def]
            return jnp.array([[1.0 / cruise_control.MASS], [0.0], [0.0]])

        def h_1(self, z):  # type: ignore[no-untyped-def]
            v_f, v_l, gap = z
            c = cruise_control
            return jnp.array([gap - c.T_HEADWAY * v_f - 0.5 * (v_l - v_f) ** 2 / (c.C_D * c.G)])

        def alpha(self, h):  # type: ignore[no-untyped-def]
            return cruise_control.GAMMA * h

    return {"joint limits": Joints, "point robot": Point, "cruise control": Cruise}


def _clf_config():  # type: ignore[no-untyped-def]
    """cbfpy's adaptive cruise control CLF-CBF, its barrier hard."""
    import jax.numpy as jnp
    from cbfpy import CLFCBFConfig

    c = cruise_control

    class Tracking(CLFCBFConfig):
        def __init__(self) -> None:
            g, m = c.G, c.MASS
            super().__init__(
                n=3, m=1, u_min=[-c.C_D * m * g], u_max=[c.C_A * m * g], relax_qp=False,
                clf_relaxation_penalty=c.CLF_PENALTY, solver_tol=SOLVER_TOL,
            )  # fmt: skip

        def f(self, z):  # type: ignore[no-untyped-def]
            return jnp.array([-c.drag(z[0]) / c.MASS, 0.0, z[1] - z[0]])

        def g(self, z):  # type: ignore[no-untyped-def]
            return jnp.array([[1.0 / c.MASS], [0.0], [0.0]])

        def h_1(self, z):  # type: ignore[no-untyped-def]
            v_f, v_l, gap = z
            return jnp.array([gap - c.T_HEADWAY * v_f - 0.5 * (v_l - v_f) ** 2 / (c.C_D * c.G)])

        def alpha(self, h):  # type: ignore[no-untyped-def]
            return c.GAMMA * h

        def V_1(self, z, z_des):  # type: ignore[no-untyped-def]
            return jnp.array([(z[0] - c.V_DES) ** 2])

        def gamma(self, v):  # type: ignore[no-untyped-def]
            return c.CLF_RATE * v

        def H(self, z):  # type: ignore[no-untyped-def]
            return jnp.eye(1) * (2.0 / c.MASS**2)

        def F(self, z):  # type: ignore[no-untyped-def]
            return jnp.array([-2.0 * c.drag(z[0]) / c.MASS**2])

    return Tracking


def compare_clf(n: int = 1000, repeats: int = 5, seed: int = 0) -> dict[str, float]:
    """The CLF-CBF row: agreement of ``u`` and the time per call (see the module docstring)."""
    import jax
    import qpax
    from cbfpy import CLFCBF

    rng = np.random.default_rng(seed)
    x = scenes("cruise control", n, rng)["x"]
    z_des = np.zeros((n, 3))  # cbfpy's CLF takes a desired state; this one ignores it
    peer = CLFCBF.from_config(_clf_config()())

    def solve(z, zd):  # type: ignore[no-untyped-def]
        p, q, a_eq, b_eq, g, h = peer.qp_data(z, zd)
        sol, _, _, _, _, _ = qpax.solve_qp(
            p, q, a_eq, b_eq, g, h, solver_tol=SOLVER_TOL, max_iter=MAX_ITER
        )
        size = 1.0 + jax.numpy.abs(h) + jax.numpy.abs(g) @ jax.numpy.abs(sol)
        solved = jax.numpy.all(jax.numpy.isfinite(sol)) & jax.numpy.all(
            g @ sol - h <= FEAS_TOL * size
        )
        return sol[: peer.m], solved

    u_peer, solved = (np.asarray(v) for v in jax.jit(jax.vmap(solve))(x, z_des))
    filt = cruise_control.tracking()
    fast = filt.compile(max_obstacles=1)
    res = fast.batch(x, None, None, None)
    both = solved.astype(bool) & (res.status_code != 2)
    diff = np.abs(res.u - u_peer).max(axis=1)[both]
    single_peer = jax.jit(peer.controller)
    vmapped = jax.jit(jax.vmap(peer.controller))
    k = min(n, 200)
    jax.block_until_ready(single_peer(x[0], z_des[0]))
    jax.block_until_ready(vmapped(x, z_des))

    def peer_single() -> None:
        for i in range(k):
            jax.block_until_ready(single_peer(x[i], z_des[i]))

    def ours_single() -> None:
        for i in range(k):
            fast(x[i], None, None)

    def ours_control() -> None:  # u and its status alone, as cbfpy's controller returns u
        for i in range(k):
            fast.control(x[i], None, None)

    return {
        "states": n,
        "compared": int(both.sum()),
        "peer_unsolved": int((~solved.astype(bool)).sum()),
        "ours_infeasible": int((res.status_code == 2).sum()),
        "max_abs_diff": float(diff.max()) if diff.size else float("nan"),
        "max_rel_diff": float(diff.max() / float(np.max(np.abs(filt.system.u_max)))),
        "peer_single_us": 1e6 * _median_time(peer_single, repeats) / k,
        "peer_vmap_us": 1e6
        * _median_time(lambda: jax.block_until_ready(vmapped(x, z_des)), repeats)
        / n,
        "ours_single_us": 1e6 * _median_time(ours_single, repeats) / k,
        "ours_control_us": 1e6 * _median_time(ours_control, repeats) / k,
        "ours_batch_us": 1e6 * _median_time(lambda: fast.batch(x, None, None, None), repeats) / n,
    }


def scenes(name: str, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random states, obstacles (point robot) and reference controls for one example."""
    if name == "joint limits":
        x = rng.uniform(-1.5, 1.5, (n, 3))
        return {"x": x, "u": rng.uniform(-3.0, 3.0, (n, 3))}
    if name == "point robot":
        x = np.hstack([rng.uniform(-1.2, 1.2, (n, 3)), rng.uniform(-1.0, 1.0, (n, 3))])
        po = rng.uniform(-2.0, 2.0, (n, 3))
        far = np.linalg.norm(po - x[:, :3], axis=1) < 0.2
        po[far] += 0.5
        o = np.hstack([po, rng.uniform(-0.5, 0.5, (n, 3))])
        return {"x": x, "o": o, "u": rng.uniform(-7.0, 7.0, (n, 3))}
    x = np.column_stack(
        [rng.uniform(0.0, 30.0, n), rng.uniform(0.0, 30.0, n), rng.uniform(5.0, 150.0, n)]
    )
    return {"x": x, "u": rng.uniform(-8000.0, 8000.0, (n, 1))}


def ours(name: str):  # type: ignore[no-untyped-def]
    """This toolkit's filter of one example, as cbfpy sees it."""
    if name == "joint limits":
        return joint_limits.build()
    if name == "point robot":
        return point_robot.build(robot_only=True)
    return cruise_control.build()


def _median_time(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def compare(name: str, n: int = 1000, repeats: int = 5, seed: int = 0) -> dict[str, float]:
    """Agreement and timing of one example (see the module docstring)."""
    import jax
    import qpax
    from cbfpy import CBF as PeerCBF

    rng = np.random.default_rng(seed)
    s = scenes(name, n, rng)
    peer = PeerCBF.from_config(_configs()[name]())
    has_o = "o" in s
    args = (s["o"],) if has_o else ()

    def solve(z, u, *a):  # type: ignore[no-untyped-def]
        p, q, a_eq, b_eq, g, h = peer.qp_data(z, u, *a)
        x, _, _, _, _, _ = qpax.solve_qp(
            p, q, a_eq, b_eq, g, h, solver_tol=SOLVER_TOL, max_iter=MAX_ITER
        )
        size = 1.0 + jax.numpy.abs(h) + jax.numpy.abs(g) @ jax.numpy.abs(x)
        solved = jax.numpy.all(jax.numpy.isfinite(x)) & jax.numpy.all(g @ x - h <= FEAS_TOL * size)
        return x[: peer.m], solved

    batched = jax.jit(jax.vmap(solve))
    u_peer, converged = (np.asarray(v) for v in batched(s["x"], s["u"], *args))
    filt = ours(name)
    fast = filt.compile(max_obstacles=1)
    obstacles = s["o"][:, None, :] if has_o else None
    mask = np.ones((n, 1)) if has_o else None
    res = fast.batch(s["x"], obstacles, mask, s["u"])
    feasible = res.status_code != 2
    both = converged.astype(bool) & feasible
    diff = np.abs(res.u - u_peer).max(axis=1)[both]
    u_scale = float(np.max(np.abs(filt.system.u_max)))
    # single calls, each on the first 200 scenes
    single_peer = jax.jit(peer.safety_filter)
    vmapped = jax.jit(jax.vmap(peer.safety_filter))
    k = min(n, 200)
    jax.block_until_ready(single_peer(s["x"][0], s["u"][0], *(a[0] for a in args)))
    jax.block_until_ready(vmapped(s["x"], s["u"], *args))
    obs_single = [s["o"][i : i + 1] for i in range(k)] if has_o else [None] * k

    def peer_single() -> None:
        for i in range(k):
            jax.block_until_ready(single_peer(s["x"][i], s["u"][i], *(a[i] for a in args)))

    def ours_single() -> None:
        for i in range(k):
            fast(s["x"][i], obs_single[i], s["u"][i])

    def ours_control() -> None:  # u and its status alone, as cbfpy's filter returns u
        for i in range(k):
            fast.control(s["x"][i], obs_single[i], s["u"][i])

    return {
        "states": n,
        "compared": int(both.sum()),
        "peer_unsolved": int((~converged.astype(bool)).sum()),
        "ours_infeasible": int((~feasible).sum()),
        "max_abs_diff": float(diff.max()) if diff.size else float("nan"),
        "max_rel_diff": float(diff.max() / u_scale) if diff.size else float("nan"),
        "peer_single_us": 1e6 * _median_time(peer_single, repeats) / k,
        "peer_vmap_us": 1e6
        * _median_time(lambda: jax.block_until_ready(vmapped(s["x"], s["u"], *args)), repeats)
        / n,
        "ours_single_us": 1e6 * _median_time(ours_single, repeats) / k,
        "ours_control_us": 1e6 * _median_time(ours_control, repeats) / k,
        "ours_batch_us": 1e6
        * _median_time(lambda: fast.batch(s["x"], obstacles, mask, s["u"]), repeats)
        / n,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--states", type=int, default=1000, help="random states per example")
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (median)")
    args = parser.parse_args(argv)
    if args.states < 1 or args.repeats < 1:
        parser.error("--states and --repeats must be positive")
    if not cbfpy_available():
        print("cbfpy is not installed: pip install cbfpy (it brings JAX); nothing to compare.")
        return 0
    print(
        "| example | states compared | max abs diff in u | relative to bound | "
        "cbfpy jit single (us) | cbfpy vmap (us/state) | ours compiled single (us) | "
        "ours control() (us) | ours batch (us/state) | single, cbfpy / ours (call, control) "
        "|\n|---|---|---|---|---|---|---|---|---|---|"
    )
    for name in ("joint limits", "point robot", "cruise control", "cruise control CLF-CBF"):
        if name.endswith("CLF-CBF"):
            r = compare_clf(args.states, args.repeats)
        else:
            r = compare(name, args.states, args.repeats)
        print(
            f"| {name} | {r['compared']} of {r['states']} | {r['max_abs_diff']:.2g} | "
            f"{r['max_rel_diff']:.2g} | {r['peer_single_us']:.1f} | {r['peer_vmap_us']:.2f} | "
            f"{r['ours_single_us']:.2f} | {r['ours_control_us']:.2f} | "
            f"{r['ours_batch_us']:.3f} | {r['peer_single_us'] / r['ours_single_us']:.0f}x, "
            f"{r['peer_single_us'] / r['ours_control_us']:.0f}x |",
            flush=True,
        )
        print(
            f"  ({r['peer_unsolved']} states cbfpy's qpax did not solve; "
            f"{r['ours_infeasible']} ours reports infeasible)",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
