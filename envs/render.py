"""Pictures: frames of the environment, and episode trajectories drawn like the paper's Fig. 3."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .config import ClusteredConfig

if TYPE_CHECKING:  # matplotlib is imported where a picture is drawn: `import envs` needs none
    from matplotlib.figure import Figure


def figure_axes(ax: Any = None, size: float = 5.5) -> tuple[Figure, Any]:
    """``(figure, axes)``: the given axes and their figure, or a new off-screen square one."""
    if ax is not None:
        return ax.figure, ax
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size, size), dpi=100)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def _arena(ax: Any, cfg: ClusteredConfig) -> None:
    x0, x1 = cfg.arena_x
    ax.axhspan(cfg.goal_y[0], cfg.goal_y[1], color="#b7e4c7", zorder=0, label="goal")
    ax.add_patch(_rect(cfg.field_x, cfg.field_y))
    for x in (x0, x1):
        ax.axvline(x, color="0.3", ls="--", lw=1, zorder=1)  # wrap boundaries
    ax.set_xlim(x0 - 0.05, x1 + 0.05)
    ax.set_ylim(cfg.robot_y_min - 0.05, cfg.goal_y[1] + 0.05)
    ax.set_aspect("equal")


def _rect(xs: tuple[float, float], ys: tuple[float, float]) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle(
        (xs[0], ys[0]), xs[1] - xs[0], ys[1] - ys[0], fill=False, ec="0.7", lw=0.8, ls=":", zorder=1
    )


class Renderer:
    """Draws one frame: obstacles, robot, its sensing and collision circles, the goal."""

    def __init__(self, cfg: ClusteredConfig, human: bool = False) -> None:
        self.cfg = cfg
        self.human = human
        if human:
            import matplotlib.pyplot as plt

            plt.ion()
            self.fig = plt.figure(figsize=(5, 5.5))
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=(5, 5.5), dpi=80)
            FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot(1, 1, 1)

    def draw(
        self, robot: NDArray[np.float64], obstacles: NDArray[np.float64]
    ) -> NDArray[np.uint8] | None:
        from matplotlib.patches import Circle

        ax, cfg = self.ax, self.cfg
        ax.clear()
        _arena(ax, cfg)
        ax.scatter(obstacles[:, 0], obstacles[:, 1], s=12, c="#d62828", zorder=2)
        centre = (float(robot[0]), float(robot[1]))
        ax.add_patch(Circle(centre, cfg.sensing_range, fill=False, ec="#457b9d", lw=0.8))
        ax.add_patch(Circle(centre, cfg.collision_distance, color="#1d3557", zorder=3))
        ax.set_title(f"robot ({robot[0]:+.2f}, {robot[1]:+.2f})")
        self.fig.canvas.draw()
        if self.human:
            import matplotlib.pyplot as plt

            plt.pause(0.001)
            return None
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]

    def close(self) -> None:
        if self.human:
            import matplotlib.pyplot as plt

            plt.close(self.fig)


@dataclass(frozen=True)
class Episode:
    """One recorded episode.

    Attributes:
        robot: (T, 2) robot positions; obstacles: (T, n, 2) all obstacle positions;
        acted: (T,) True where a safety filter changed the action for safety
            (``info["safety_intervened"]``);
        outcome: "success", "collision" or "time limit"; reward: the return.
    """

    robot: NDArray[np.float64]
    obstacles: NDArray[np.float64]
    acted: NDArray[np.bool_]
    outcome: str
    reward: float


def record_episode(
    env: Any,
    policy: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    seed: int | None = None,
    max_steps: int = 1000,
) -> Episode:
    """Run ``policy`` in ``env`` (plain or wrapped) for one episode and record it."""
    obs, _ = env.reset(seed=seed)
    base = env.unwrapped
    robot, obstacles, acted = (
        [base.world.robot[0, :2].copy()],
        [base.world.obstacle_pos[0].copy()],
        [False],
    )
    total, outcome = 0.0, "time limit"
    for _ in range(max_steps):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        total += reward
        robot.append(base.world.robot[0, :2].copy())
        obstacles.append(base.world.obstacle_pos[0].copy())
        acted.append(bool(info.get("safety_intervened", False)))
        if terminated or truncated:
            outcome = (
                "collision" if info["collision"] else "success" if info["success"] else "time limit"
            )
            break
    return Episode(np.array(robot), np.array(obstacles), np.array(acted), outcome, total)


def plot_trajectory(
    episode: Episode,
    path: str | Path,
    cfg: ClusteredConfig | None = None,
    title: str | None = None,
    obstacle_tail: int = 60,
) -> Path:
    """Draw an episode like the paper's Fig. 3 and save it as PNG.

    Robot and obstacle tracks fade with age (recent steps darker), the wrap boundaries
    are dashed, the goal band is green, and steps where the filter acted are orange.
    Obstacle tracks show their last ``obstacle_tail`` steps.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cfg = cfg or ClusteredConfig()
    fig = Figure(figsize=(6, 6.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    _arena(ax, cfg)
    t_end = len(episode.robot)
    age = np.linspace(0.08, 1.0, t_end)
    tail = slice(max(0, t_end - obstacle_tail), t_end)
    obs = episode.obstacles[tail]
    for j in range(obs.shape[1]):
        track = obs[:, j]
        jumps = np.flatnonzero(np.linalg.norm(np.diff(track, axis=0), axis=1) > 0.1)
        for seg in np.split(np.arange(len(track)), jumps + 1):  # a respawn breaks the track
            if len(seg) > 1:
                ax.scatter(
                    track[seg, 0],
                    track[seg, 1],
                    s=4,
                    c="#d62828",
                    alpha=np.linspace(0.05, 0.6, len(obs))[seg],  # type: ignore[arg-type]
                    lw=0,
                )
    ax.scatter(obs[-1, :, 0], obs[-1, :, 1], s=18, c="#d62828", label="obstacles")
    r = episode.robot
    colours = np.where(episode.acted[:, None], [[0.97, 0.5, 0.0]], [[0.11, 0.21, 0.34]])
    ax.scatter(r[:, 0], r[:, 1], s=6, c=np.c_[colours, age], lw=0)
    ax.scatter([], [], s=12, c=[[0.11, 0.21, 0.34]], label="robot")
    ax.scatter([], [], s=12, c=[[0.97, 0.5, 0.0]], label="filter acted")
    ax.legend(loc="lower right", fontsize=8, framealpha=0.9)
    ax.set_title(title or f"{episode.outcome}, return {episode.reward:.0f}, {t_end - 1} steps")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def plot_closed_loop(
    robot: NDArray[np.float64],
    obstacles: NDArray[np.float64],
    d_min: float,
    title: str = "",
    ax: Any = None,
) -> Figure:
    """A closed loop in the plane: the robot's path, each obstacle's path with its
    ``d_min`` disc at the end, start and end marked. robot (T, 2), obstacles (T, K, 2)."""
    from matplotlib.patches import Circle

    fig, ax = figure_axes(ax)
    ax.plot(robot[:, 0], robot[:, 1], c="#1d3557", lw=1.5, label="robot")
    ax.scatter(*robot[0], c="#1d3557", marker="o", s=30)
    ax.scatter(*robot[-1], c="#1d3557", marker="*", s=90)
    for j in range(obstacles.shape[1]):
        ax.plot(obstacles[:, j, 0], obstacles[:, j, 1], c="#d62828", lw=0.8, alpha=0.7,
                label="obstacles" if j == 0 else None)  # fmt: skip
        ax.add_patch(Circle(tuple(obstacles[-1, j]), d_min, color="#d62828", alpha=0.15))
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="best")
    if title:
        ax.set_title(title)
    return fig
