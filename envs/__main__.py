"""``python -m envs``: run one SSA-filtered episode of the clustered environment and draw it.

A simple goal-seeking policy (full policy authority upward) behind the paper's SSA;
the trajectory is saved as a PNG drawn like the paper's Fig. 3.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np

from safefilter import SSA, ControlAffineSystem, ObstacleModel, SafetyIndex

from . import SafetyFilterWrapper, plot_trajectory, record_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0, help="the episode's seed (default 0)")
    parser.add_argument(
        "--out",
        default=str(Path(tempfile.gettempdir()) / "trajectory.png"),
        help="where to save the picture (default: trajectory.png in the temporary folder)",
    )
    args = parser.parse_args()
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), 0.12, 1.0)
    env = SafetyFilterWrapper(gym.make("ClusteredDynamic-v0"), SSA(index, eta=0.5))

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.clip([-0.2 * obs[2], 0.02 - obs[3]], -0.005, 0.005)

    episode = record_episode(env, policy, seed=args.seed)
    path = plot_trajectory(episode, args.out, title=f"SSA, seed {args.seed}: {episode.outcome}")
    print(
        f"seed {args.seed}: {episode.outcome} after {len(episode.robot) - 1} steps, "
        f"return {episode.reward:.0f}, filter acted on {int(episode.acted.sum())} steps; "
        f"saved {path}"
    )


if __name__ == "__main__":
    main()
