"""Steps per second of the clustered dynamic environment, single and vector, with and
without the compiled SSA in front, next to a per-obstacle Python loop version of the
same dynamics, all in one process.

Run: python benchmarks/env_speed.py [--steps 3000]
"""

from __future__ import annotations

import argparse
import math
import random
import time

import numpy as np

from envs import ClusteredDynamicEnv, ClusteredDynamicVectorEnv, SafetyFilterWrapper
from envs.config import ClusteredConfig
from safefilter import SSA, ControlAffineSystem, ObstacleModel, SafetyIndex


class LoopEnv:
    """The same dynamics written the straightforward way: a Python loop per obstacle."""

    def __init__(self, seed: int = 0) -> None:
        self.cfg = ClusteredConfig()
        self.rng = random.Random(seed)
        self.reset()

    def _spawn(self, t0: int, cx: float, cy: float, clearance: float) -> list:
        cfg, r = self.cfg, self.rng
        b = [r.uniform(*cfg.b_range) * r.choice((-1, 1)) for _ in range(2)]
        a = [r.uniform(*cfg.a_range) * r.choice((-1, 1)) for _ in range(2)]
        while True:
            c = [r.uniform(*cfg.field_x), r.uniform(*cfg.field_y)]
            if math.hypot(c[0] - cx, c[1] - cy) >= clearance:
                return [a, b, c, t0]

    def reset(self) -> None:
        cfg = self.cfg
        self.t = 0
        self.robot = [cfg.robot_start[0], cfg.robot_start[1], 0.0, 0.0]
        self.obstacles = [
            self._spawn(-cfg.initial_age, *cfg.robot_start, 0.1) for _ in range(cfg.num_obstacles)
        ]

    def step(self, u) -> tuple:
        cfg, r = self.cfg, self.robot
        for i in (0, 1):
            r[2 + i] = min(max(r[2 + i] + u[i], -cfg.v_max), cfg.v_max)
        r[0] = (r[0] + r[2] + 1.0) % 2.0 - 1.0
        r[1] = max(r[1] + r[3], cfg.robot_y_min)
        self.t += 1
        best, nearest, sensed = math.inf, None, []
        for k, (a, b, c, t0) in enumerate(self.obstacles):
            s = self.t - t0
            x, y = a[0] * s * s + b[0] * s + c[0], a[1] * s * s + b[1] * s + c[1]
            if not (
                cfg.field_x[0] <= x <= cfg.field_x[1] and cfg.field_y[0] <= y <= cfg.field_y[1]
            ):
                self.obstacles[k] = self._spawn(self.t, r[0], r[1], 0.15)
                a, b, c, t0 = self.obstacles[k]
                x, y = c
            dx = (r[0] - x + 1.0) % 2.0 - 1.0
            dy = r[1] - y
            d = math.hypot(dx, dy)
            if d < cfg.sensing_range:
                sensed.append((r[0] - dx, y, 2 * a[0] * s + b[0], 2 * a[1] * s + b[1]))
            if d < best:
                best, nearest = d, (dx, dy)
        obs = np.array([*r, *nearest])
        collision = best < cfg.collision_distance
        success = cfg.goal_y[0] <= r[1] <= cfg.goal_y[1]
        return obs, collision or success, sensed


def _median_step_us(step, actions) -> float:
    times = np.empty(len(actions))
    for i, a in enumerate(actions):
        t = time.perf_counter_ns()
        step(a)
        times[i] = time.perf_counter_ns() - t
    return float(np.median(times)) / 1e3


def _single(env, actions):
    env.reset(seed=0)

    def step(a):
        if step.done:
            env.reset()
        *_, te, tr, _ = env.step(a)
        step.done = te or tr

    step.done = False
    return _median_step_us(step, actions)


def _loop(actions):
    env = LoopEnv()

    def step(a):
        if env.done:
            env.reset()
        env.done = env.step(a)[1]

    env.done = False
    return _median_step_us(step, actions)


def _vector(env, n, steps, seed=0):
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-0.005, 0.005, (steps, n, 2)) + [0.0, 0.002]
    return _median_step_us(env.step, acts)


def main(steps: int = 3000, vector_steps: int = 300) -> list[tuple[str, float, float]]:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.005, 0.005, (steps, 2)) + [0.0, 0.002]
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), 0.12, 1.0)
    fast = SSA(index, eta=0.5).compile(max_obstacles=8)
    rows = [
        ("Python loop per obstacle, single", 1, _loop(actions)),
        ("ClusteredDynamicEnv", 1, _single(ClusteredDynamicEnv(), actions)),
        (
            "ClusteredDynamicEnv + compiled SSA",
            1,
            _single(SafetyFilterWrapper(ClusteredDynamicEnv(), fast), actions),
        ),
    ]
    for n in (64, 1024):
        rows.append(
            (
                f"ClusteredDynamicVectorEnv({n})",
                n,
                _vector(ClusteredDynamicVectorEnv(n), n, vector_steps),
            )
        )
    rows.append(
        (
            "ClusteredDynamicVectorEnv(1024) + compiled SSA (batch)",
            1024,
            _vector(SafetyFilterWrapper(ClusteredDynamicVectorEnv(1024), fast), 1024, vector_steps),
        )
    )
    single = rows[1][2]
    print(f"median over {steps} single steps / {vector_steps} vector steps\n")
    print("| environment | median us per call | env steps per second | vs single env |")
    print("| --- | ---: | ---: | ---: |")
    out = []
    for name, n, us in rows:
        sps = n / us * 1e6
        print(f"| {name} | {us:.1f} | {sps:,.0f} | {sps / (1e6 / single):.1f}x |")
        out.append((name, us, sps))
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--vector-steps", type=int, default=300)
    args = parser.parse_args()
    main(args.steps, args.vector_steps)
