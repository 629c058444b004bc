"""N clustered dynamic environments stepped together with array operations."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from .clustered import (
    ControlAuthority,
    check_action,
    check_options,
    check_seed,
    control_spaces,
    observation_space,
)
from .config import ClusteredConfig
from .core import World


class ClusteredDynamicVectorEnv(ControlAuthority, VectorEnv):
    """``num_envs`` copies of :class:`envs.ClusteredDynamicEnv` in one set of arrays.

    Sub-environment i seeded with s behaves exactly as a single environment seeded with
    s (``reset(seed=s)`` seeds sub-environment i with ``s + i``, as gymnasium does).
    Autoreset follows gymnasium's ``NEXT_STEP`` mode: the step after an episode ends
    resets that sub-environment, ignores its action and returns reward 0. The time limit
    (``max_episode_steps``) truncates, as gymnasium's ``TimeLimit`` does (a step that
    terminates at the limit is also truncated).

    ``info`` holds arrays with a leading ``num_envs`` axis: ``robot_state`` (N, 4),
    ``obstacles`` (N, max_sensed, 4): the sensed obstacles nearest first, wrap applied,
    zero-padded, ``obstacles_mask`` (N, max_sensed), ``num_sensed`` (N,) (may exceed
    max_sensed: the farther ones are then left out), ``collision``, ``success``,
    ``cost``, ``min_distance``.

    Separate vector environments are independent and may be stepped from separate
    threads; one stepped from two threads at once raises ``RuntimeError``. It pickles
    and deep-copies.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self, num_envs: int, max_episode_steps: int = 1000, backend: str = "auto", **config: Any
    ) -> None:
        for name, value in (("num_envs", num_envs), ("max_episode_steps", max_episode_steps)):
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"{name} must be a positive integer; got {value!r}.")
        if num_envs < 1 or max_episode_steps < 1:
            raise ValueError(
                f"num_envs and max_episode_steps must be positive; got {num_envs}, "
                f"{max_episode_steps}."
            )
        self.cfg = ClusteredConfig.from_kwargs(**config)
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.single_action_space, self.single_filter_action_space = control_spaces(self.cfg)
        self.single_observation_space = observation_space(self.cfg)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.filter_action_space = batch_space(self.single_filter_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._obs_dtype = np.dtype(self.cfg.observation_dtype)
        self.world = World(self.cfg, num_envs, cap=self.cfg.max_sensed, backend=backend)
        self._rngs: list[np.random.Generator] = []
        self._needs_reset = np.zeros(num_envs, dtype=bool)
        self._started = False

    @property
    def policy_action_space(self) -> spaces.Box:
        """The learner's range: ``action_space`` (kept for code written before it was)."""
        return self.action_space  # type: ignore[return-value]

    @property
    def single_policy_action_space(self) -> spaces.Box:
        """The learner's range: ``single_action_space``."""
        return self.single_action_space  # type: ignore[return-value]

    def _reset_envs(self, envs: NDArray[np.intp]) -> None:
        keys = np.array(
            [self._rngs[i].integers(0, 2**63, dtype=np.uint64) for i in envs], dtype=np.uint64
        )
        self.world.reset(envs, keys)

    def reset(
        self, *, seed: Any = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray, dict[str, Any]]:
        check_options(options)
        if seed is None or np.ndim(seed) == 0:
            first = check_seed(seed)
            seeds = [None if first is None else first + i for i in range(self.num_envs)]
        else:
            if len(seed) != self.num_envs:
                raise ValueError(f"seed must have {self.num_envs} entries; got {len(seed)}.")
            seeds = [check_seed(s) for s in seed]
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        with self.world.guard:
            self._reset_envs(np.arange(self.num_envs))
        self._needs_reset[:] = False
        self._started = True
        return self.world.out["obs"].astype(self._obs_dtype), self._info()

    def step(
        self, actions: NDArray[np.float64]
    ) -> tuple[NDArray, NDArray, NDArray, NDArray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step().")
        u = self._clip(check_action(actions, (self.num_envs, 2), "actions"))
        with self.world.guard:
            resetting = self._needs_reset.copy()
            self.world.step(u)
            if resetting.any():
                self._reset_envs(np.flatnonzero(resetting))
            out = self.world.out
            terminated = np.logical_or(out["collision"], out["success"]) & ~resetting
            truncated = (self.world.t >= self.max_episode_steps) & ~resetting  # as TimeLimit
            reward = np.where(resetting, 0.0, out["reward"])
            self._needs_reset = terminated | truncated
            return out["obs"].astype(self._obs_dtype), reward, terminated, truncated, self._info()

    def _info(self) -> dict[str, Any]:
        out = self.world.out
        collision = out["collision"].copy()
        return {
            "robot_state": self.world.robot.copy(),
            "obstacles": out["sensed"].copy(),
            "obstacles_mask": out["sensed_mask"].copy(),
            "num_sensed": out["num_sensed"].copy(),
            "collision": collision,
            "success": out["success"].copy(),
            "cost": collision.astype(np.float64),
            "min_distance": out["min_distance"].copy(),
        }
