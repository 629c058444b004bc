"""CPO through the experiment runner: the same records, checkpoints and resume as TD3.

One policy update after every ``cpo.episodes_per_update`` episodes (the on-policy
batch), or, with ``cpo.batch_steps``, after the first episode that brings the batch to
that many environment steps. The cost is the environment's ``info["cost"]`` (1 on a
collision step); the policy acts in normalised units, clipped to the policy's range, with
no filter.
"""

from __future__ import annotations

import time
from dataclasses import fields
from typing import Any

import numpy as np
import torch

from .config import RunConfig
from .cpo import CPO, Batch, CPOConfig, ObsNormalizer, collect
from .trainer_base import ACT_DIM, OBS_DIM, TrainerBase


def merge(batches: list[Batch], episodes: list[int]) -> Batch:
    """One batch from several (episode-weighted means for the per-episode figures)."""
    cat = {
        f.name: torch.cat([getattr(b, f.name) for b in batches])
        for f in fields(Batch)
        if f.name not in ("episode_cost", "episode_length")
    }
    n = float(sum(episodes))
    cost = sum(b.episode_cost * k for b, k in zip(batches, episodes, strict=True)) / n
    length = sum(b.episode_length * k for b, k in zip(batches, episodes, strict=True)) / n
    return Batch(**cat, episode_cost=cost, episode_length=length)


class CPOTrainer(TrainerBase):
    """The runner's trainer interface (``run_episode``, ``state``, ``load``) for CPO."""

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        s = cfg.cpo
        constants = CPOConfig.preset(
            s.preset, hidden=s.hidden, max_kl=s.max_kl, cost_limit=s.cost_limit,
            obs_normalize=s.obs_normalize, episode_constraint=s.episode_constraint,
        )  # fmt: skip
        self.agent = CPO(OBS_DIM, ACT_DIM, constants)
        self.norm = ObsNormalizer(OBS_DIM) if constants.obs_normalize else None
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.pending: list[Batch] = []

    def run_episode(self) -> dict[str, Any]:
        start = time.perf_counter()
        cfg, env = self.cfg, self.env
        last: dict[str, Any] = {}
        seen = {"min_distance": np.inf}

        norm = self.norm if self.norm is not None else (lambda o: o)

        def reset() -> np.ndarray:
            obs, info = env.reset(seed=cfg.seed if self.episode == 0 else None)
            seen["min_distance"] = float(info["min_distance"])
            return norm(obs)

        def step(a: np.ndarray) -> tuple[np.ndarray, float, float, bool, bool]:
            obs, r, terminated, truncated, info = env.step(np.clip(a, -1.0, 1.0) * self.max_action)
            last.update(info)
            seen["min_distance"] = min(seen["min_distance"], float(info["min_distance"]))
            return norm(obs), float(r), float(info["cost"]), bool(terminated), bool(truncated)

        batch, summary = collect(self.agent, reset, step, 1, self.gen)
        self.pending.append(batch)
        if self._batch_full():
            self.agent.update(merge(self.pending, [1] * len(self.pending)))
            self.pending = []
        steps = int(summary[0]["steps"])
        self.episode += 1
        self.total_steps += steps
        outcome = "collision" if last["collision"] else "success" if last["success"] else "failure"
        return {
            "episode": self.episode - 1,
            "outcome": outcome,
            "reward": summary[0]["reward"],
            "learner_reward": summary[0]["reward"],
            "steps": steps,
            "total_steps": self.total_steps,
            "interventions": 0,
            "projections": 0,
            "infeasible_steps": 0,
            "min_distance": seen["min_distance"],
            "wall_time": time.perf_counter() - start,
        }

    def _batch_full(self) -> bool:
        s = self.cfg.cpo
        if s.batch_steps:
            return sum(b.obs.shape[0] for b in self.pending) >= s.batch_steps
        return len(self.pending) >= s.episodes_per_update

    def state(self) -> dict[str, Any]:
        return {
            **self.base_state(),
            "policy": self.agent.policy.state_dict(),
            "v_r": self.agent.v_r.state_dict(),
            "v_c": self.agent.v_c.state_dict(),
            "vf_opt": self.agent.vf_opt.state_dict(),
            "pending": [{f.name: getattr(b, f.name) for f in fields(Batch)} for b in self.pending],
            "gen": self.gen.get_state(),
            **({"obs_norm": self.norm.state()} if self.norm is not None else {}),
        }

    def load(self, state: dict[str, Any]) -> None:
        self.agent.policy.load_state_dict(state["policy"])
        self.agent.v_r.load_state_dict(state["v_r"])
        self.agent.v_c.load_state_dict(state["v_c"])
        self.agent.vf_opt.load_state_dict(state["vf_opt"])
        self.pending = [Batch(**b) for b in state["pending"]]
        self.gen.set_state(state["gen"])
        if self.norm is not None:
            self.norm.load(state["obs_norm"])
        self.load_base(state)
