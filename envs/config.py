"""Every constant of the paper's clustered dynamic environment, with its default.

Values are those of ``docs/reference-setup.md`` (units: arena units and steps,
dt = 1).
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class ClusteredConfig:
    """Constants of :class:`envs.ClusteredDynamicEnv`; every field is a keyword argument."""

    num_obstacles: int = 50
    """Number of moving obstacles."""
    arena_x: tuple[float, float] = (-1.0, 1.0)
    """The robot's x range; leaving one side re-enters at the other (wrap-around)."""
    robot_y_min: float = -1.0
    """The robot's y is clamped from below here (no upper bound but the goal)."""
    goal_y: tuple[float, float] = (1.0, 1.2)
    """The goal band in y (over the whole x range): entering it ends with success."""
    field_x: tuple[float, float] = (-0.95, 0.95)
    """Obstacle field in x; an obstacle leaving it is replaced by a fresh one."""
    field_y: tuple[float, float] = (-0.95, 1.0)
    """Obstacle field in y."""
    robot_start: tuple[float, float] = (0.0, -1.0)
    """The robot's start position (at rest)."""
    v_max: float = 0.02
    """Per-axis velocity bound: v <- clip(v + u, -v_max, v_max)."""
    policy_u_max: float = 0.005
    """Per-axis acceleration range of a learning policy: the environment's
    ``action_space`` (what generic RL libraries scale their policies to)."""
    filter_u_max: float = 0.04
    """Per-axis acceleration range a safety filter may apply (8x the policy's authority):
    ``filter_action_space``, used only inside ``env.filter_authority()`` (see
    :class:`envs.ClusteredDynamicEnv`)."""
    b_range: tuple[float, float] = (1e-3, 1e-2)
    """|b| of an obstacle path x(s) = a s^2 + b s + c, per axis, random sign."""
    a_range: tuple[float, float] = (5e-6 / 5, 1e-4 / 5)
    """|a| of an obstacle path, per axis, random sign."""
    spawn_clearance_start: float = 0.1
    """Minimum distance of a new obstacle's c from the robot's start, at reset."""
    spawn_clearance: float = 0.15
    """Minimum distance of a respawned obstacle from the robot's current position."""
    initial_age: int = 100
    """At reset every obstacle has been moving this many steps (t0 = -initial_age)."""
    collision_distance: float = 0.03
    """A robot-obstacle distance below this is a collision (terminates)."""
    sensing_range: float = 0.18
    """Obstacles closer than this are reported to a safety filter in ``info``."""
    goal_reward: float = 2000.0
    """Reward on reaching the goal."""
    collision_reward: float = -500.0
    """Reward on a collision."""
    max_sensed: int = 8
    """Vector env only: sensed obstacles reported per env (nearest first, padded)."""
    observation_dtype: str = "float32"
    """dtype of the observations, "float32" (what learners use) or "float64"; ``info``'s
    robot state and obstacles, which safety filters read, stay float64."""

    def __post_init__(self) -> None:
        positive = (
            "num_obstacles",
            "v_max",
            "policy_u_max",
            "filter_u_max",
            "collision_distance",
            "sensing_range",
            "max_sensed",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive; got {getattr(self, name)!r}.")
        for name in ("arena_x", "goal_y", "field_x", "field_y", "b_range", "a_range"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name} must be (low, high) with low < high; got {(lo, hi)}.")
        if self.observation_dtype not in ("float32", "float64"):
            raise ValueError(
                f"observation_dtype must be 'float32' or 'float64'; got {self.observation_dtype!r}."
            )
        if self.policy_u_max > self.filter_u_max:
            raise ValueError(
                f"policy_u_max {self.policy_u_max} exceeds filter_u_max {self.filter_u_max}; "
                "the environment accepts at most filter_u_max."
            )

    @classmethod
    def from_kwargs(cls, **kwargs: object) -> ClusteredConfig:
        """Build from keyword arguments, naming any unknown one."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise TypeError(f"unknown environment option(s) {unknown}; known: {sorted(known)}.")
        return cls(**kwargs)  # type: ignore[arg-type]
