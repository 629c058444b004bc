"""``python -m safefilter``: a short demo of every filter on a few moving obstacles.

A double-integrator robot (the paper's bounds) heads for y = 1 with a proportional
reference control while five obstacles cross its path; each filter guards the same
reference for the same scene (SSA also compiled to C). One line per filter:
interventions, infeasible steps, closest approach and the median time per call.
"""

from __future__ import annotations

import argparse
import textwrap
from collections.abc import Callable

import numpy as np

from . import (
    CBF,
    SSA,
    AdaptedSSA,
    CodegenError,
    ControlAffineSystem,
    FilterResult,
    LinearCBF,
    ObstacleModel,
    ProbabilisticShield,
    SafetyIndex,
)


def _scene(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pos = np.column_stack([rng.uniform(-0.4, 0.4, n), rng.uniform(0.1, 0.8, n)])
    vel = rng.uniform(-0.006, 0.006, (n, 2))
    return np.hstack([pos, vel])


def run(seed: int = 0, steps: int = 150, n_obstacles: int = 5, sensing: float = 0.18) -> None:
    system = ControlAffineSystem.double_integrator(dim=2, u_max=0.04, v_max=0.02)
    obstacle = ObstacleModel.constant_velocity(dim=2)
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)
    filters: dict[str, Callable[..., FilterResult] | None] = {
        "none": None,
        "SSA": SSA(index, eta=0.5),
        "AdaptedSSA": AdaptedSSA(index, eta=0.5),
        "CBF (phi)": CBF(index, gamma=0.5),
        "LinearCBF": LinearCBF(system, obstacle),
        "Shield": ProbabilisticShield(index),
    }
    try:
        filters["SSA (C)"] = SSA(index, eta=0.5).compile(max_obstacles=max(n_obstacles, 1))
    except CodegenError as exc:
        print(f"(no compiled row: {exc})")
    print(f"robot from (0, -0.3) to y = 1, {n_obstacles} obstacles, seed {seed}, {steps} steps")
    print(
        f"{'filter':<12}{'acted':>7}{'infeasible':>12}{'min dist':>10}{'final y':>9}{'us/call':>9}"
    )
    for name, filt in filters.items():
        x = np.array([0.0, -0.3, 0.0, 0.0])
        obs = _scene(seed, n_obstacles)
        acted = infeasible = 0
        min_d, times = np.inf, list[float]()
        for _ in range(steps):
            v_goal = np.clip([-0.1 * x[0], 1.0 - x[1]], -0.015, 0.015)  # inside |v| <= 0.02
            u_ref = np.clip(v_goal - x[2:], -0.005, 0.005)
            u = u_ref
            if filt is not None:
                d = np.linalg.norm(obs[:, :2] - x[:2], axis=1)
                r = filt(x, obs[d < sensing], u_ref)
                u, times = r.u, times + [r.solve_time]
                acted += r.intervened
                infeasible += r.status == "infeasible"
            x[2:] = np.clip(x[2:] + u, -0.02, 0.02)
            x[:2] += x[2:]
            obs[:, :2] += obs[:, 2:]
            min_d = min(min_d, float(np.linalg.norm(obs[:, :2] - x[:2], axis=1).min()))
        us = f"{1e6 * np.median(times):9.0f}" if times else f"{'-':>9}"
        print(f"{name:<12}{acted:>7}{infeasible:>12}{min_d:>10.3f}{x[1]:>9.2f}{us}")
    print(LEGEND)


LEGEND = """
acted       steps where the filter changed the reference control
infeasible  steps where no control met every constraint (the least-violating one was applied)
min dist    the closest the robot came to an obstacle's centre; 'none' shows the collision
            course. The index keeps d >= d_min = 0.12 for obstacles it senses (within 0.18):
            a filter slightly below it entered the margin, one step of this discrete-time
            robot at a time or at a step without a safe control (LinearCBF's linear barrier,
            its one infeasible step), without touching an obstacle
final y     where the robot ended (start -0.3, goal 1): filters trade progress for safety;
            AdaptedSSA's metric makes the direction clear of the obstacles the cheap one,
            here away from those closing in, so it ends behind its start
us/call     median time of one call; SSA (C) is the same SSA compiled to C
A good result: every filter's min dist near 0.12 or above, far from 'none', with no or few
infeasible steps, and the compiled call in microseconds."""


def main() -> None:
    parser = argparse.ArgumentParser(
        prog="python -m safefilter",
        description=textwrap.fill(" ".join(__doc__.split("\n\n")[1].split()), 88),
        epilog=LEGEND,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--seed", type=int, default=0, help="the obstacles' draw (default 0)")
    parser.add_argument(
        "--steps", type=int, default=150, help="time steps of the closed loop (default 150)"
    )
    parser.add_argument(
        "--obstacles", type=int, default=5, help="moving obstacles in the scene (default 5)"
    )
    args = parser.parse_args()
    run(args.seed, args.steps, args.obstacles)


if __name__ == "__main__":
    main()
