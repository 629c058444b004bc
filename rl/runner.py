"""One run: one variant, one seed, from scratch, written as it goes and resumable.

A run appends one JSON line per finished episode to its records file (a header line
first, written once: the config, its hash, the commit the run started on) and checkpoints
the whole training state (networks, optimisers, buffers, every RNG, the episode counter)
at episode boundaries, at most every ``checkpoint_seconds`` and at the end. A run killed
at any point (SIGKILL included) and started again resumes from its last checkpoint and
recomputes the episodes after it, each checked against the record already there: every
episode is recorded exactly once, with the numbers an uninterrupted run would have
written (for a fixed seed on one machine; ``wall_time`` aside).

The invariant, kept by :mod:`rl.records` (the lock, the strict reading, checkpoints bound
to their records by digest and checksum): *a records file holds episodes 0..n-1 exactly
once, each written by one process of one run, or the runner refuses with a message that
names the file and what to do.* Checkpoints load with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import numpy as np
import torch

from .book import RunBook
from .buffers import ReplayBuffer, concat
from .config import CPOSettings, RunConfig, StopRule
from .cpo_runner import CPOTrainer
from .exploration import RND, perturbed_copy
from .processes import stop_cleanly
from .records import (
    read_records,  # noqa: F401  (re-exported: the runner's readers import it from here)
    run_lock,
)
from .td3 import TD3, Batch
from .trainer_base import ACT_DIM, OBS_DIM, TrainerBase, environment  # noqa: F401
from .variants import variant

log = logging.getLogger("rl.runner")
ABLATION_TAGS = {"bootstrap_terminal": "bootstrap-terminal", "absolute_target_noise": "abs-noise"}
"""Folder and table suffixes of the TD3 ablations (:class:`rl.config.TD3Config`)."""


def learner_reward(
    reward: SupportsFloat, action: np.ndarray, info: dict[str, Any], penalty: bool
) -> float:
    """The reward the learner sees: Penalty+SSA+RL subtracts ``||a_filter - a||^2`` on
    steps where the filter intervened for safety (elsewhere a_filter = a, as in the
    authors' filter, which acts only when some phi > 0)."""
    if penalty and info.get("safety_intervened", False):
        return float(reward) - float(np.sum((info["u_applied"] - action) ** 2))
    return float(reward)


@dataclass
class _EpisodeTally:
    """What an episode's record counts, as its steps go by."""

    min_distance: float
    steps: int = 0
    reward: float = 0.0
    learned: float = 0.0
    interventions: int = 0
    projections: int = 0
    infeasible: int = 0
    conflicts: Counter[int] = field(default_factory=Counter)
    """Infeasible steps by the number of obstacles in their conflict."""
    plans: Counter[str] = field(default_factory=Counter)
    """A predictive filter's steps by its plan ("kept", "modified", "backup", "none")."""
    one_step_infeasible: int = 0
    """A predictive filter's steps where its one-step filter had no safe control."""
    info: dict[str, Any] = field(default_factory=dict)


class Trainer(TrainerBase):
    """The training loop every variant shares; the variant switches parts on as data."""

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        td3 = cfg.td3
        self.agent = TD3(OBS_DIM, ACT_DIM, td3, action_scale=float(self.max_action[0]))
        self.agent.portable = cfg.dtype == "portable"  # it acts with the portable kernels
        self.buffer = ReplayBuffer(OBS_DIM, ACT_DIM, td3.buffer_size)
        self.demo = ReplayBuffer(OBS_DIM, ACT_DIM, td3.buffer_size) if self.variant.lfd else None
        self.rnd = (
            RND(OBS_DIM, cfg.rnd_hidden, cfg.rnd_out, cfg.rnd_lr) if self.variant.rnd else None
        )
        self.rng = np.random.default_rng(cfg.seed)  # action noise and batch sampling
        self.psn_gen = torch.Generator().manual_seed(cfg.seed)

    # -- one update ------------------------------------------------------------------
    def batch(self) -> Batch | None:
        """The next update's batch (LfD's mix, RND's bonus added, its predictor trained),
        or None while the buffer holds no more than ``learning_starts`` transitions."""
        td3, dev = self.cfg.td3, self.agent.device
        if self.buffer.size <= td3.learning_starts:
            return None
        if self.demo is not None and self.demo.size > self.cfg.lfd_min:
            n_demo = round(self.cfg.lfd_fraction * td3.batch_size)
            batch = concat(
                self.buffer.sample(td3.batch_size - n_demo, self.rng, dev),
                self.demo.sample(n_demo, self.rng, dev),
            )
        else:
            batch = self.buffer.sample(td3.batch_size, self.rng, dev)
        if self.rnd is not None:
            batch.reward = batch.reward + self.rnd.intrinsic(batch.next_obs)
            self.rnd.train_step(batch.next_obs)
        return batch

    def update(self) -> None:
        """One TD3 update, if the buffer is past ``learning_starts``."""
        batch = self.batch()
        if batch is not None:
            self.agent.update(batch)

    # -- one episode, one step at a time -------------------------------------------------
    def run_episode(self) -> dict[str, Any]:
        """Train through one episode; returns its record."""
        self.begin_episode()
        while True:
            done = self.env_step()
            self.update()
            if done:
                return self.end_episode()

    def begin_episode(self) -> None:
        """Reset the environment (and draw PSN's actor) for the next episode."""
        cfg = self.cfg
        self._start = time.perf_counter()
        self._obs, info = self.env.reset(seed=cfg.seed if self.episode == 0 else None)
        psn = self.variant.psn
        self._actor = (
            perturbed_copy(self.agent.actor, cfg.psn_std, self.psn_gen, self.agent.portable)
            if psn
            else None
        )
        self._ep = _EpisodeTally(min_distance=float(info["min_distance"]))

    @property
    def observation(self) -> np.ndarray:
        """What the policy acts on at the next step."""
        return self._obs

    @property
    def acts_with_learner(self) -> bool:
        """Whether the next step's action is the learner's actor's (not PSN's copy)."""
        return self._actor is None

    def env_step(self, policy: np.ndarray | None = None) -> bool:
        """Act (with exploration noise), step the environment, store the transition;
        returns whether the episode ended. The update of the step comes after this.
        ``policy``: the learner's action at :attr:`observation`, where the caller has
        computed it (a population, for every member at once)."""
        v, ep = self.variant, self._ep
        a = self.agent.act(self._obs, self._actor) if policy is None else policy
        if not v.psn:
            noise = self.rng.normal(0.0, self.cfg.td3.exploration_noise, ACT_DIM)
            a = np.clip(a + noise, -1.0, 1.0)
        action = a * self.max_action
        next_obs, r, terminated, truncated, info = self.env.step(action)
        safety = bool(info.get("safety_intervened", False))
        r_learn = learner_reward(r, action, info, v.penalty)
        to_demo = self.demo is not None and safety
        if not to_demo or self.cfg.lfd_buffers == "both":
            self.buffer.add(self._obs, a, r_learn, next_obs, terminated, truncated)
        if to_demo:  # LfD: the filter's action, as a demonstration
            demo_a = info["u_applied"] / self.max_action
            self.demo.add(self._obs, demo_a, r_learn, next_obs, terminated, truncated)  # type: ignore[union-attr]
        ep.steps += 1
        ep.reward += float(r)
        ep.learned += r_learn
        ep.interventions += safety
        ep.projections += info.get("filter_status", "passthrough") != "passthrough"
        ep.infeasible += info.get("filter_status") == "infeasible"
        if info.get("conflict") is not None:
            ep.conflicts[info["conflict"].obstacles] += 1
        if info.get("plan") is not None:
            ep.plans[info["plan"]] += 1
            ep.one_step_infeasible += info["one_step_status"] == "infeasible"
        ep.min_distance = min(ep.min_distance, float(info["min_distance"]))
        ep.info = info
        self._obs = next_obs
        return bool(terminated or truncated)

    def end_episode(self) -> dict[str, Any]:
        """Count the finished episode; returns its record."""
        ep, info = self._ep, self._ep.info
        self.episode += 1
        self.total_steps += ep.steps
        outcome = "collision" if info["collision"] else "success" if info["success"] else "failure"
        record = {
            "episode": self.episode - 1,
            "outcome": outcome,
            "reward": ep.reward,
            "learner_reward": ep.learned,
            "steps": ep.steps,
            "total_steps": self.total_steps,
            "interventions": ep.interventions,
            "projections": ep.projections,
            "infeasible_steps": ep.infeasible,
            "conflicts": {str(k): ep.conflicts[k] for k in sorted(ep.conflicts)},
            "min_distance": ep.min_distance,
            "wall_time": time.perf_counter() - self._start,
        }
        if ep.plans:  # a predictive filter's
            record["one_step_infeasible_steps"] = ep.one_step_infeasible
            record["plans"] = {k: ep.plans[k] for k in sorted(ep.plans)}
        return record

    # -- checkpoints -----------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            **self.base_state(),
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "demo": None if self.demo is None else self.demo.state_dict(),
            "rnd": None if self.rnd is None else self.rnd.full_state(),
            "rng": self.rng.bit_generator.state,
            "psn_rng": self.psn_gen.get_state(),
        }

    def load(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        self.buffer.load_state_dict(state["buffer"])
        if self.demo is not None:
            self.demo.load_state_dict(state["demo"])
        if self.rnd is not None:
            self.rnd.load_full_state(state["rnd"])
        self.rng.bit_generator.state = state["rng"]
        self.psn_gen.set_state(state["psn_rng"])
        self.load_base(state)


def make_trainer(cfg: RunConfig) -> TrainerBase:
    """The variant's trainer: :class:`Trainer` (TD3) or :class:`rl.cpo_runner.CPOTrainer`."""
    if variant(cfg.variant).algo == "cpo":
        return CPOTrainer(cfg)
    return Trainer(cfg)


@dataclass(frozen=True)
class RunPaths:
    """Where one run keeps its records (committed) and its checkpoint (not)."""

    records: Path
    checkpoint: Path

    @classmethod
    def of(cls, cfg: RunConfig, results: Path, checkpoints: Path) -> RunPaths:
        from .variants import slug

        folder = slug(cfg.variant)
        if cfg.robot_model != "one_step":
            folder += f"-{cfg.robot_model}"
        if cfg.index_k != 1.0:
            folder += f"-k{cfg.index_k:g}"
        for name, tag in ABLATION_TAGS.items():  # an ablation's runs never share a folder
            if getattr(cfg.td3, name):
                folder += f"-{tag}"
        if cfg.variant == "CPO":
            if cfg.cpo.preset != "ours":
                folder += f"-{cfg.cpo.preset}"
            for name, (tag, _) in CPOSettings.OPTIONS.items():
                if getattr(cfg.cpo, name):
                    folder += f"-{tag}"
            if cfg.cpo.batch_steps:
                folder += f"-steps{cfg.cpo.batch_steps}"
        name = f"{folder}/seed{cfg.seed}"
        return cls(results / "records" / f"{name}.jsonl", checkpoints / f"{name}.pt")


def run(
    cfg: RunConfig,
    stop: StopRule,
    paths: RunPaths,
    checkpoint_seconds: float = 60.0,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    threads: int | None = 1,
    flush_denormal: bool = False,
    allow_mixed: bool = False,
) -> list[dict[str, Any]]:
    """Train (or resume) the run until ``stop`` holds; returns its episode records.

    The run holds its records' lock throughout and keeps the invariant of
    :mod:`rl.records`. ``threads`` sets torch's thread count (one per run; resume is
    bit-exact for a fixed count). ``flush_denormal`` flushes subnormal floats to zero,
    which speeds the CPU update by 5-10% but sets the process's floating-point mode for
    everything in it: the sweep workers (processes of their own) use it, an in-process
    call does not by default. A run must be resumed with the setting it started with.
    ``allow_mixed``: resume a run that other sources started (:class:`rl.book.RunBook`).

    Raises:
        ValueError: the records file belongs to a run with another configuration.
        RecordsError: the records or the checkpoint break the invariant (see its message),
            or another process is writing the run (:class:`~rl.records.RunLockedError`).
    """
    if threads is not None:
        torch.set_num_threads(threads)  # one core per run; also keeps resume bit-exact
    if flush_denormal:
        torch.set_flush_denormal(True)
    with stop_cleanly(), run_lock(paths.records):
        return _run_locked(cfg, stop, paths, checkpoint_seconds, on_episode, allow_mixed)


def _run_locked(
    cfg: RunConfig,
    stop: StopRule,
    paths: RunPaths,
    checkpoint_seconds: float,
    on_episode: Callable[[dict[str, Any]], None] | None,
    allow_mixed: bool = False,
) -> list[dict[str, Any]]:
    book = RunBook(cfg, stop, paths, checkpoint_seconds, allow_mixed)
    try:
        if book.finished:
            return book.records
        trainer = make_trainer(cfg)
        book.start(trainer)
        while not book.finished:
            rec = book.add(trainer.run_episode())
            if on_episode is not None:
                on_episode(rec)
            if book.checkpoint_due():
                book.save(trainer.state())
    finally:
        book.close()
    return book.records
