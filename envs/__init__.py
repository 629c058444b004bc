"""envs: the paper's clustered dynamic environment, its vector form, the filter wrapper.

Importing this package registers ``"ClusteredDynamic-v0"`` (1000-step time limit).
"""

from gymnasium.envs.registration import register, registry

from .clustered import ClusteredDynamicEnv
from .compare import (
    FilterStats,
    compare_filters,
    first_divergence,
    goal_seeking_policy,
    plot_control_space,
    stats_table,
)
from .config import ClusteredConfig
from .render import Episode, plot_closed_loop, plot_trajectory, record_episode
from .vector import ClusteredDynamicVectorEnv
from .wrappers import SafetyFilterVectorWrapper, SafetyFilterWrapper

if "ClusteredDynamic-v0" not in registry:
    register(
        id="ClusteredDynamic-v0",
        entry_point="envs.clustered:ClusteredDynamicEnv",
        max_episode_steps=1000,
    )

__all__ = [
    "ClusteredConfig",
    "ClusteredDynamicEnv",
    "ClusteredDynamicVectorEnv",
    "Episode",
    "FilterStats",
    "SafetyFilterVectorWrapper",
    "SafetyFilterWrapper",
    "compare_filters",
    "first_divergence",
    "goal_seeking_policy",
    "plot_closed_loop",
    "plot_control_space",
    "stats_table",
    "plot_trajectory",
    "record_episode",
]
