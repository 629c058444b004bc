"""The clustered dynamic world for N environments at once, with array operations only.

The single and the vector environment both run this code (the single one with N = 1),
so they agree step for step. Obstacles draw their paths from a counter-based random
stream: the numbers of obstacle slot j's n-th spawn in an environment are a hash of
(that environment's episode key, j, n, draw index). An environment's episode key comes
from its own ``np_random`` at reset, so the episode depends only on that generator, not
on how many environments run beside it.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .config import ClusteredConfig

_M1, _M2, _M3 = (
    np.uint64(0x9E3779B97F4A7C15),
    np.uint64(0xBF58476D1CE4E5B9),
    np.uint64(0x94D049BB133111EB),
)
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))
SPAWN_TRIES = 16
"""Candidate positions drawn per spawn; the first one clear of the robot is used."""


def _mix(z: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """SplitMix64's finaliser (wrapping uint64 arithmetic)."""
    z = (z ^ (z >> _S30)) * _M2
    z = (z ^ (z >> _S27)) * _M3
    return z ^ (z >> _S31)


def uniforms(key: NDArray[np.uint64], slot: NDArray, count: NDArray, draws: int) -> NDArray:
    """``draws`` uniforms in [0, 1) for each (key, slot, count); shape (..., draws)."""
    with np.errstate(over="ignore"):
        base = _mix(key * _M1 + _mix(slot.astype(np.uint64) * _M1 + count.astype(np.uint64)))
        z = _mix(base[..., None] + (np.arange(1, draws + 1, dtype=np.uint64) * _M1))
    return (z >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)


def wrap_dx(dx: NDArray[np.float64], width: float) -> NDArray[np.float64]:
    """The x offset to the nearest periodic image: into [-width/2, width/2)."""
    half = 0.5 * width
    return (dx + half) % width - half


class Exclusive:
    """A guard that raises, rather than waits, when a second thread enters it."""

    def __init__(self, what: str) -> None:
        self.what = what
        self._lock = threading.Lock()

    def __enter__(self) -> None:
        if not self._lock.acquire(blocking=False):
            raise RuntimeError(
                f"{self.what} is being used from two threads at once; give each thread its "
                "own environment (separate environments are independent)."
            )

    def __exit__(self, *exc: object) -> None:
        self._lock.release()


class World:
    """State of N clustered dynamic environments, advanced in place.

    Separate worlds share nothing (the C backend keeps no state of its own), so they may
    be stepped from separate threads; ``guard`` makes concurrent use of one world raise.
    A world pickles by its arrays and re-attaches the compiled step on the other side.

    Attributes:
        robot: (N, 4) robot states (x, y, vx, vy).
        t: (N,) the step count of each environment's episode.
        a, b, c: (N, n, 2) obstacle path coefficients; t0: (N, n) their spawn steps.
        obstacle_pos, obstacle_vel: (N, n, 2) the obstacles now. They are advanced
            incrementally, ``x(s+1) = x(s) + v(s) + a`` and ``v(s+1) = v(s) + 2a``, which
            is the path x(s) = a s^2 + b s + c up to rounding.
        key: (N,) episode keys; spawns: (N, n) spawn counters per obstacle slot.
        out: what the last step or reset produced, every array with a leading N axis:
            ``obs`` (N, 6), ``reward``, ``collision``, ``success``, ``min_distance``,
            ``sensed`` (N, cap, 4) the sensed obstacles nearest first (positions as seen
            across the wrap boundary, zero-padded), ``sensed_mask`` (N, cap),
            ``num_sensed`` (N,) (all within range, possibly more than cap).

    Args:
        cfg: the constants. num_envs: N. cap: sensed obstacles kept per environment.
        backend: "c" (compiled, the default when a C compiler is found), "numpy" (the
            reference implementation) or "auto".
    """

    def __init__(
        self, cfg: ClusteredConfig, num_envs: int, cap: int, backend: str = "auto"
    ) -> None:
        self.cfg = cfg
        n, k = num_envs, cfg.num_obstacles
        self.width = cfg.arena_x[1] - cfg.arena_x[0]
        self.robot = np.zeros((n, 4))
        self.t = np.zeros(n, dtype=np.int64)
        self.a, self.b, self.c = np.zeros((n, k, 2)), np.zeros((n, k, 2)), np.zeros((n, k, 2))
        self.t0 = np.zeros((n, k))
        self.key = np.zeros(n, dtype=np.uint64)
        self.spawns = np.zeros((n, k), dtype=np.uint64)
        self.obstacle_pos = np.zeros((n, k, 2))
        self.obstacle_vel = np.zeros((n, k, 2))
        self._two_a = np.zeros((n, k, 2))
        self._lo = np.array([cfg.field_x[0], cfg.field_y[0]])
        self._hi = np.array([cfg.field_x[1], cfg.field_y[1]])
        self.cap = min(cap, k)
        self.u = np.zeros((n, 2))
        self.out = {
            "obs": np.zeros((n, 6)),
            "reward": np.zeros(n),
            "collision": np.zeros(n, dtype=np.bool_),
            "success": np.zeros(n, dtype=np.bool_),
            "min_distance": np.zeros(n),
            "sensed": np.zeros((n, self.cap, 4)),
            "sensed_mask": np.zeros((n, self.cap), dtype=np.bool_),
            "num_sensed": np.zeros(n, dtype=np.int64),
        }
        if backend not in ("auto", "c", "numpy"):
            raise ValueError(f"backend must be 'auto', 'c' or 'numpy'; got {backend!r}.")
        self._requested = backend
        self.guard = Exclusive("this environment")
        self._attach()

    def _attach(self) -> None:
        self.native = None
        if self._requested != "numpy":
            from .native import NativeWorld

            self.native = NativeWorld.load(self, required=self._requested == "c")
        self.backend = "numpy" if self.native is None else "c"

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["native"], state["guard"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.guard = Exclusive("this environment")
        self._attach()

    # -- obstacles ----------------------------------------------------------------
    def _spawn(
        self,
        env: NDArray[np.intp],
        slot: NDArray[np.intp],
        t0: NDArray | float,
        centre: NDArray[np.float64],
        clearance: float,
    ) -> None:
        """Draw new paths for the given (env, slot) pairs, c clear of ``centre`` (M, 2)."""
        cfg = self.cfg
        u = uniforms(self.key[env], slot, self.spawns[env, slot], 8 + 2 * SPAWN_TRIES)
        self.spawns[env, slot] += np.uint64(1)
        sign = np.where(u[:, 2:4] < 0.5, -1.0, 1.0)
        b = sign * (cfg.b_range[0] + (cfg.b_range[1] - cfg.b_range[0]) * u[:, 0:2])
        sign = np.where(u[:, 6:8] < 0.5, -1.0, 1.0)
        a = sign * (cfg.a_range[0] + (cfg.a_range[1] - cfg.a_range[0]) * u[:, 4:6])
        cand = u[:, 8:].reshape(-1, SPAWN_TRIES, 2)
        cand = np.stack(
            [
                cfg.field_x[0] + (cfg.field_x[1] - cfg.field_x[0]) * cand[..., 0],
                cfg.field_y[0] + (cfg.field_y[1] - cfg.field_y[0]) * cand[..., 1],
            ],
            axis=-1,
        )
        rel = cand - centre[:, None, :]
        rel[..., 0] = wrap_dx(rel[..., 0], self.width)
        dist = np.sqrt(rel[..., 0] * rel[..., 0] + rel[..., 1] * rel[..., 1])
        ok = dist >= clearance
        pick = np.where(ok.any(axis=1), ok.argmax(axis=1), dist.argmax(axis=1))
        self.a[env, slot], self.b[env, slot] = a, b
        self.c[env, slot] = cand[np.arange(len(pick)), pick]
        self.t0[env, slot] = t0
        s = (self.t[env] - self.t0[env, slot])[:, None]
        self.obstacle_pos[env, slot] = (a * s + b) * s + self.c[env, slot]
        self.obstacle_vel[env, slot] = 2.0 * a * s + b
        self._two_a[env, slot] = 2.0 * a

    def _respawn_outside(self, envs: NDArray[np.intp] | None = None) -> None:
        """Replace the obstacles that left the field (only in ``envs`` where given)."""
        pos = self.obstacle_pos if envs is None else self.obstacle_pos[envs]
        out = ((pos < self._lo) | (pos > self._hi)).any(axis=2)
        env, slot = np.nonzero(out)
        if envs is not None:
            env = envs[env]
        if len(env):
            self._spawn(env, slot, self.t[env], self.robot[env, :2], self.cfg.spawn_clearance)

    def reset(self, envs: NDArray[np.intp], keys: NDArray[np.uint64]) -> None:
        """Start new episodes in the given environments with the given episode keys."""
        cfg = self.cfg
        k = cfg.num_obstacles
        self.key[envs] = keys
        if self.native is not None:
            self.native.reset(envs)
            return
        self.t[envs] = 0
        self.spawns[envs] = 0
        self.robot[envs] = [cfg.robot_start[0], cfg.robot_start[1], 0.0, 0.0]
        env = np.repeat(envs, k)
        slot = np.tile(np.arange(k), len(envs))
        self._spawn(
            env,
            slot,
            -float(cfg.initial_age),
            np.tile(cfg.robot_start, (len(env), 1)),
            cfg.spawn_clearance_start,
        )
        self._respawn_outside(envs)
        self._outcome()

    def set_obstacles(
        self,
        env: int,
        positions: ArrayLike,
        velocities: ArrayLike | None = None,
        park: tuple[float, float] = (0.9, 0.9),
    ) -> None:
        """Stage a scene: env's first K obstacles at ``positions`` (K, 2) moving at constant
        ``velocities`` (default at rest), the others parked at rest at ``park``."""
        pos = np.asarray(positions, dtype=float).reshape(-1, 2)
        vel = np.zeros_like(pos) if velocities is None else np.asarray(velocities, float)
        k = len(pos)
        if k > self.cfg.num_obstacles or vel.shape != pos.shape:
            raise ValueError(
                f"need at most {self.cfg.num_obstacles} positions and as many velocities; "
                f"got {pos.shape} and {vel.shape}."
            )
        self.obstacle_pos[env] = park
        self.obstacle_pos[env, :k] = pos
        self.obstacle_vel[env] = 0.0
        self.obstacle_vel[env, :k] = vel
        self.a[env] = self._two_a[env] = 0.0
        self.b[env] = self.obstacle_vel[env]
        self.t0[env] = self.t[env]
        self.c[env] = self.obstacle_pos[env]

    # -- one step -------------------------------------------------------------------
    def step(self, u: NDArray[np.float64]) -> None:
        """Advance every environment by one step under accelerations u (N, 2)."""
        self.u[:] = u
        if self.native is not None:
            self.native.step()
            return
        cfg = self.cfg
        r = self.robot
        v = r[:, 2:]  # np.clip is slow on small arrays; minimum/maximum are not
        v += np.maximum(np.minimum(self.u, cfg.filter_u_max), -cfg.filter_u_max)
        np.minimum(v, cfg.v_max, out=v)
        np.maximum(v, -cfg.v_max, out=v)
        r[:, :2] += v
        x = r[:, 0]
        out = (x < cfg.arena_x[0]) | (x >= cfg.arena_x[1])  # wrap only those outside
        x[out] = (x[out] - cfg.arena_x[0]) % self.width + cfg.arena_x[0]
        np.maximum(r[:, 1], cfg.robot_y_min, out=r[:, 1])
        self.t += 1
        self.obstacle_pos += self.obstacle_vel
        self.obstacle_pos += self.a
        self.obstacle_vel += self._two_a
        self._respawn_outside()
        self._outcome()

    def _outcome(self) -> None:
        """Fill :attr:`out` from the current state (the NumPy reference)."""
        cfg, out = self.cfg, self.out
        n = len(self.t)
        rel = self.robot[:, None, :2] - self.obstacle_pos
        dx = rel[..., 0]
        half = 0.5 * self.width
        wrap = (dx < -half) | (dx >= half)  # only those outside, so N envs agree with 1
        dx[wrap] = wrap_dx(dx[wrap], self.width)
        dist = np.sqrt(rel[..., 0] * rel[..., 0] + rel[..., 1] * rel[..., 1])
        rows = np.arange(n)
        nearest = dist.argmin(axis=1)
        out["obs"][:, :4] = self.robot
        out["obs"][:, 4:] = rel[rows, nearest]
        min_d = dist[rows, nearest]
        out["min_distance"][:] = min_d
        collision = min_d < cfg.collision_distance
        y = self.robot[:, 1]
        success = (y >= cfg.goal_y[0]) & (y <= cfg.goal_y[1]) & ~collision
        out["collision"][:], out["success"][:] = collision, success
        out["reward"][:] = np.where(
            collision, cfg.collision_reward, np.where(success, cfg.goal_reward, 0.0)
        )
        order = np.argsort(dist, axis=1, kind="stable")[:, : self.cap]
        near_d = dist[rows[:, None], order]
        mask = near_d < cfg.sensing_range
        sensed = out["sensed"]
        sensed[..., :2] = self.robot[:, None, :2] - rel[rows[:, None], order]
        sensed[..., 2:] = self.obstacle_vel[rows[:, None], order]
        sensed[~mask] = 0.0
        out["sensed_mask"][:] = mask
        out["num_sensed"][:] = np.count_nonzero(dist < cfg.sensing_range, axis=1)
