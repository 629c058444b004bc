"""A 3-D point robot avoiding a moving obstacle while staying inside a box.

The double integrator ``p_dot = v, v_dot = u`` (|u_i| <= 5), an obstacle moving at
constant velocity, and two indices in one CBF (gain 3):

- the lookahead barrier on the obstacle (relative degree one):
  ``h = d - T (v_o - v) . (p - p_o) / d - r_robot - r_obstacle - padding``, phi = -h;
- the box ``[-1, 1]^3`` on the position (relative degree two in the acceleration),
  lifted with k = 1: ``phi + phi_dot``, the high-order barrier.

A PD controller pulls the robot toward a goal outside the box, past the obstacle.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from safefilter import CBF, ControlAffineSystem, ObstacleModel, SafetyIndex, StateIndex
from verify import Simulation, simulate

if not __package__:  # run as a script from any folder: python examples/point_robot.py
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from examples._figure import finish, main  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.figure import Figure

U_MAX = 5.0
GAMMA = 3.0
LOOKAHEAD = 2.0
RADII = 0.25 + 0.25
PADDING = 0.1
BOX = 1.0
LIFT = 1.0
GOAL = np.array([1.6, 0.9, 0.4])
X0 = np.array([-0.8, -0.7, -0.3, 0.0, 0.0, 0.0])
OBSTACLE0 = np.array([[0.9, 0.55, 0.2, -0.12, -0.1, -0.04]])


def system() -> ControlAffineSystem:
    """The 3-D double integrator, state (p, v), control the acceleration."""
    return ControlAffineSystem.double_integrator(dim=3, u_max=U_MAX, v_max=None)


def barrier(
    robot: ControlAffineSystem, obstacle: ObstacleModel, robot_only: bool = False
) -> SafetyIndex:
    """phi = -h of the lookahead barrier (see the module docstring)."""
    p, v = robot.robot_position(3), robot.robot_velocity(3)
    dp = p - obstacle.position
    d = ca.norm_2(dp)
    closing = ca.dot(obstacle.velocity - v, dp) / d
    h = d - LOOKAHEAD * closing - RADII - PADDING
    return SafetyIndex(robot, obstacle, -h, name="obstacle", robot_only=robot_only)


def box(robot: ControlAffineSystem) -> StateIndex:
    """Rows p - 1 and -1 - p, lifted to relative degree one with k = LIFT."""
    return StateIndex.box(robot, robot.robot_position(3), -BOX, BOX, lift=LIFT, name="box")


def build(robot_only: bool = False) -> CBF:
    """The filter: both indices in one CBF."""
    robot = system()
    obstacle = ObstacleModel.constant_velocity(dim=3)
    return CBF([barrier(robot, obstacle, robot_only), box(robot)], gamma=GAMMA)


def nominal(x: NDArray[np.float64], t: float) -> NDArray[np.float64]:
    """PD control toward GOAL (gains 1 and 1)."""
    del t
    return -1.0 * (x[:3] - GOAL) - 1.0 * x[3:]


def run(filt: object | None = None, duration: float = 20.0, dt: float = 0.01) -> Simulation:
    """The closed loop (``filt`` may be the compiled filter)."""
    return simulate(filt or build(), X0, OBSTACLE0, nominal, duration, dt, substeps=2)


def safety(sim: Simulation) -> NDArray[np.float64]:
    """(T, 7) the barrier h and the box margins 1 - |p_i| per axis side; >= 0 where held."""
    p, v = sim.x[:, :3], sim.x[:, 3:]
    po, vo = sim.obstacles[:, 0, :3], sim.obstacles[:, 0, 3:]
    dp = p - po
    d = np.linalg.norm(dp, axis=1)
    h = d - LOOKAHEAD * np.sum((vo - v) * dp, axis=1) / d - RADII - PADDING
    return np.column_stack([h, BOX - p, p + BOX])


def plot(sim: Simulation, path: str | Path | None = None) -> Figure:
    """The path in three projections with the box and the obstacle, and the margins."""
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 4, figsize=(14, 3.6))
    for ax, (i, j) in zip(axs[:3], [(0, 1), (0, 2), (1, 2)], strict=True):
        ax.add_patch(
            plt.Rectangle((-BOX, -BOX), 2 * BOX, 2 * BOX, fill=False, color="blue", ls="--")
        )
        ax.plot(sim.x[:, i], sim.x[:, j], label="robot")
        ax.plot(sim.obstacles[:, 0, i], sim.obstacles[:, 0, j], color="red", label="obstacle")
        ax.plot(*GOAL[[i, j]], "k*", label="goal")
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[i])
        ax.set_ylabel("xyz"[j])
    axs[0].legend(fontsize=7, loc="lower right")
    margins = safety(sim)
    axs[3].plot(sim.t, margins[:, 0], color="red", label="obstacle barrier h")
    axs[3].plot(sim.t, margins[:, 1:].min(axis=1), color="blue", label="box margin")
    axs[3].axhline(0, color="k", lw=0.6)
    axs[3].set_xlabel("t [s]")
    axs[3].legend(fontsize=7)
    return finish(fig, "3-D point robot: a moving obstacle and a box in one CBF (gain 3)", path)


def _draw(out: Path) -> str:
    sim = run(build().compile(max_obstacles=1))
    plot(sim, out)
    return f"smallest margin {safety(sim).min():.4f} (>= 0: every constraint held)"


if __name__ == "__main__":
    main("point_robot", __doc__, _draw)
