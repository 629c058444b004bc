"""envs: the paper's clustered dynamic environment, its vector form, the filter wrapper.

Importing this package registers ``"ClusteredDynamic-v0"`` (1000-step time limit).
"""

from gymnasium.envs.registration import register, registry

from .clustered import ClusteredDynamicEnv
from .config import ClusteredConfig
from .render import Episode, plot_trajectory, record_episode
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
    "SafetyFilterVectorWrapper",
    "SafetyFilterWrapper",
    "plot_trajectory",
    "record_episode",
]
