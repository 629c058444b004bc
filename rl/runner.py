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

import json
import logging
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, SupportsFloat

import numpy as np
import torch

from .buffers import ReplayBuffer, concat
from .config import RunConfig, StopRule
from .cpo_runner import CPOTrainer
from .exploration import RND, perturbed_copy
from .records import (
    RecordsError,
    episode_line,
    load_checkpoint,
    move_aside,
    open_append,
    read_lines,
    read_records,  # noqa: F401  (re-exported: the runner's readers import it from here)
    run_lock,
    same_episode,
    save_checkpoint,
    truncate_torn,
    write_atomic,
)
from .td3 import TD3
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


class Trainer(TrainerBase):
    """The training loop every variant shares; the variant switches parts on as data."""

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(cfg)
        td3 = cfg.td3
        self.agent = TD3(OBS_DIM, ACT_DIM, td3, action_scale=float(self.max_action[0]))
        self.buffer = ReplayBuffer(OBS_DIM, ACT_DIM, td3.buffer_size)
        self.demo = ReplayBuffer(OBS_DIM, ACT_DIM, td3.buffer_size) if self.variant.lfd else None
        self.rnd = (
            RND(OBS_DIM, cfg.rnd_hidden, cfg.rnd_out, cfg.rnd_lr) if self.variant.rnd else None
        )
        self.rng = np.random.default_rng(cfg.seed)  # action noise and batch sampling
        self.psn_gen = torch.Generator().manual_seed(cfg.seed)

    # -- one update ------------------------------------------------------------------
    def update(self) -> None:
        td3, dev = self.cfg.td3, self.agent.device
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
        self.agent.update(batch)

    # -- one episode -----------------------------------------------------------------
    def run_episode(self) -> dict[str, Any]:
        """Train through one episode; returns its record."""
        start = time.perf_counter()
        cfg, v = self.cfg, self.variant
        obs, info = self.env.reset(seed=cfg.seed if self.episode == 0 else None)
        actor = perturbed_copy(self.agent.actor, cfg.psn_std, self.psn_gen) if v.psn else None
        steps = interventions = projections = infeasible = 0
        reward = learned = 0.0
        min_distance = float(info["min_distance"])
        noise = cfg.td3.exploration_noise
        while True:
            a = self.agent.act(obs, actor)
            if not v.psn:
                a = np.clip(a + self.rng.normal(0.0, noise, ACT_DIM), -1.0, 1.0)
            action = a * self.max_action
            next_obs, r, terminated, truncated, info = self.env.step(action)
            safety = bool(info.get("safety_intervened", False))
            r_learn = learner_reward(r, action, info, v.penalty)
            self.buffer.add(obs, a, r_learn, next_obs, terminated, truncated)
            if self.demo is not None and safety:
                self.demo.add(
                    obs,
                    info["u_applied"] / self.max_action,
                    r_learn,
                    next_obs,
                    terminated,
                    truncated,
                )
            if self.buffer.size > cfg.td3.learning_starts:
                self.update()
            steps += 1
            reward += float(r)
            learned += r_learn
            interventions += safety
            projections += info.get("filter_status", "passthrough") != "passthrough"
            infeasible += info.get("filter_status") == "infeasible"
            min_distance = min(min_distance, float(info["min_distance"]))
            obs = next_obs
            if terminated or truncated:
                break
        self.episode += 1
        self.total_steps += steps
        outcome = "collision" if info["collision"] else "success" if info["success"] else "failure"
        return {
            "episode": self.episode - 1,
            "outcome": outcome,
            "reward": reward,
            "learner_reward": learned,
            "steps": steps,
            "total_steps": self.total_steps,
            "interventions": interventions,
            "projections": projections,
            "infeasible_steps": infeasible,
            "min_distance": min_distance,
            "wall_time": time.perf_counter() - start,
        }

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


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            cwd=Path(__file__).resolve().parent,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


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
) -> list[dict[str, Any]]:
    """Train (or resume) the run until ``stop`` holds; returns its episode records.

    The run holds its records' lock throughout and keeps the invariant of
    :mod:`rl.records`. ``threads`` sets torch's thread count (one per run; resume is
    bit-exact for a fixed count). ``flush_denormal`` flushes subnormal floats to zero,
    which speeds the CPU update by 5-10% but sets the process's floating-point mode for
    everything in it: the sweep workers (processes of their own) use it, an in-process
    call does not by default. A run must be resumed with the setting it started with.

    Raises:
        ValueError: the records file belongs to a run with another configuration.
        RecordsError: the records or the checkpoint break the invariant (see its message),
            or another process is writing the run (:class:`~rl.records.RunLockedError`).
    """
    if threads is not None:
        torch.set_num_threads(threads)  # one core per run; also keeps resume bit-exact
    if flush_denormal:
        torch.set_flush_denormal(True)
    with run_lock(paths.records):
        return _run_locked(cfg, stop, paths, checkpoint_seconds, on_episode)


def _read_or_move_aside(paths: RunPaths) -> tuple[Any, list[dict[str, Any]], list[str], bool]:
    try:
        return read_lines(paths.records)
    except RecordsError as exc:
        moved = move_aside(paths.records)
        if paths.checkpoint.exists():  # its records are gone: it cannot be resumed from
            moved += move_aside(paths.checkpoint)
        raise RecordsError(
            f"{exc}. The file breaks the records invariant (episodes 0..n-1, once each), so "
            f"it was moved aside ({', '.join(map(str, moved))}); run again to start this run "
            "afresh, or restore the file if it was damaged by hand."
        ) from None


def _run_locked(
    cfg: RunConfig,
    stop: StopRule,
    paths: RunPaths,
    checkpoint_seconds: float,
    on_episode: Callable[[dict[str, Any]], None] | None,
) -> list[dict[str, Any]]:
    header, records, lines, torn = _read_or_move_aside(paths)
    want = cfg.config_hash()
    if header is not None and header.get("config_hash") != want:
        raise ValueError(
            f"{paths.records} holds a run with config hash {header.get('config_hash')}, not "
            f"{want} ({cfg.variant}, seed {cfg.seed}); use another --out directory (with its "
            "own --checkpoints) or remove it."
        )
    if stop.done([r["reward"] for r in records]):
        return records
    trainer = make_trainer(cfg)
    if paths.checkpoint.exists() or paths.checkpoint.is_symlink():
        state = load_checkpoint(paths.checkpoint, paths.records, lines)
        if state["config_hash"] != want:
            raise RecordsError(
                f"{paths.checkpoint} is a checkpoint of config {state['config_hash']}, not "
                f"{want}; remove it to start this run afresh."
            )
        trainer.load(state)
    elif records:
        log.warning(
            "%s: no checkpoint; the run restarts from episode 0 and checks every recomputed "
            "episode against its record", paths.records,
        )  # fmt: skip
    done = trainer.episode
    if header is None:
        head = {"header": {"config": cfg.to_dict(), "config_hash": want, "commit": git_commit()}}
        write_atomic(paths.records, (json.dumps(head) + "\n").encode())
    elif torn:
        truncate_torn(paths.records)  # a kill mid-line: that line was never a record
    recorded, records = records, records[:done]
    last_save = time.monotonic()
    with open_append(paths.records) as out:
        while not stop.done([r["reward"] for r in records]):
            rec = trainer.run_episode()
            i = rec["episode"]
            if i < len(recorded):  # recomputed after the checkpoint: must be what is there
                if not same_episode(rec, recorded[i]):
                    raise RecordsError(
                        f"{paths.records}: episode {i} recomputed from the checkpoint differs "
                        f"from its record ({recorded[i]} vs {rec}): the code or the machine "
                        "changed since it was written. Resume it where it was written, or "
                        "move the file aside to restart the run."
                    )
                rec = recorded[i]
            else:
                line = episode_line(rec)
                out.write(line + "\n")
                out.flush()
                lines.append(line)
            records.append(rec)
            if on_episode is not None:
                on_episode(rec)
            finished = stop.done([r["reward"] for r in records])
            if finished or time.monotonic() - last_save >= checkpoint_seconds:
                save_checkpoint(
                    paths.checkpoint, trainer.state(), paths.records, lines[: len(records)]
                )
                last_save = time.monotonic()
    return records
