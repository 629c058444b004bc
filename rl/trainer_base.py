"""What every trainer of a run shares: its environment, its seeding, its counters and the
part of its checkpoint that restores them.

:class:`rl.runner.Trainer` (TD3 and the paper's variants) and
:class:`rl.cpo_runner.CPOTrainer` both derive from :class:`TrainerBase`; the runner
(:func:`rl.runner.run`) needs only ``run_episode``, ``state``, ``load`` and ``episode``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .config import RunConfig
from .variants import make_env, variant

OBS_DIM, ACT_DIM = 6, 2


def environment(cfg: RunConfig) -> tuple[Any, np.ndarray]:
    """The run's environment (behind its variant's filter) and the policy's action bound."""
    env = make_env(
        variant(cfg.variant), cfg.robot_model, cfg.filter_slots, cfg.max_episode_steps,
        cfg.index_k,
    )  # fmt: skip
    # the exact float64 bound of the learner's range (the float32 space's is 1e-10 short)
    bound = env.unwrapped.cfg.policy_u_max  # type: ignore[attr-defined]
    return env, np.full(ACT_DIM, bound, dtype=np.float64)


class TrainerBase:
    """Seeds torch with the run's seed, makes the environment, counts episodes and steps.

    Subclasses build their learner after ``super().__init__`` (so the seed's stream is
    consumed in the same order by every run of a config) and extend :meth:`state` and
    :meth:`load` with their own parts.
    """

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg, self.variant = cfg, variant(cfg.variant)
        torch.manual_seed(cfg.seed)
        self.env, self.max_action = environment(cfg)
        self.episode, self.total_steps = 0, 0
        self.torch_gen: torch.Generator | None = None
        """The run's torch stream once the run owns one (a population member does, from
        the state the global stream had after the member was built); None: the global
        stream, as a single run uses it."""

    def own_torch_stream(self) -> torch.Generator:
        """Move the run onto a generator of its own, continuing the global stream."""
        self.torch_gen = torch.Generator()
        self.torch_gen.set_state(torch.get_rng_state())
        return self.torch_gen

    def run_episode(self) -> dict[str, Any]:
        """Train through one episode; returns its record."""
        raise NotImplementedError

    def state(self) -> dict[str, Any]:
        """The whole training state, for a checkpoint (``base_state`` and the learner's)."""
        raise NotImplementedError

    def load(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state`."""
        raise NotImplementedError

    def base_state(self) -> dict[str, Any]:
        """The shared part of a checkpoint: identity, counters, torch's and the env's RNG."""
        return {
            "config_hash": self.cfg.config_hash(),
            "episode": self.episode,
            "total_steps": self.total_steps,
            "torch_rng": (
                torch.get_rng_state() if self.torch_gen is None else self.torch_gen.get_state()
            ),
            "env_rng": self.env.unwrapped.np_random.bit_generator.state,
        }

    def load_base(self, state: dict[str, Any]) -> None:
        """Restore the shared part (after the subclass restored its learner)."""
        self.episode, self.total_steps = int(state["episode"]), int(state["total_steps"])
        if self.torch_gen is None:
            torch.set_rng_state(state["torch_rng"])
        else:
            self.torch_gen.set_state(state["torch_rng"])
        if self.episode > 0:  # the next reset continues the environment's own stream
            self.env.reset(seed=self.cfg.seed)  # creates np_random; then its saved state
            self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]
