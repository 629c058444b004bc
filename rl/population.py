"""Many runs in one process: a population of TD3 runs, their networks stacked.

Each member is a :class:`rl.runner.Trainer` (its own environment, filter, buffers, RNG
streams, records file and checkpoint) whose learner is a slot of one
:class:`rl.stacked.StackedTD3`. The population moves in lockstep: every member takes one
environment step, then every member past its warm-up takes its TD3 update, all in one
stacked call. A member whose episode ends is recorded and checkpointed by its own
:class:`rl.book.RunBook`, exactly as a single run is; a member that finishes leaves and
the next queued run takes its slot, so the stack stays full until the queue is empty.

What a member computes depends on nothing but its own config (``rl.stacked`` says why),
so its records are the same whichever runs share its population, in whatever order, and
a member resumed from its checkpoint (after SIGKILL, say) continues bit for bit. They are
not the numbers of the single trainer: a population run has ``trainer="population"`` in
its config (and its hash) and header, and is resumed only by a population.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from .book import RunBook
from .config import RunConfig, StopRule
from .processes import keep_freed_memory, stop_cleanly
from .records import RecordsError, run_lock
from .runner import RunPaths, Trainer
from .stacked import StackedTD3


@dataclass
class _Member:
    index: int  # position in the caller's list
    trainer: Trainer
    book: RunBook
    lock: contextlib.ExitStack


def owned(obj: Any) -> Any:
    """``obj`` with every tensor copied (a member's parameters are views of the stack,
    and saving a view would save every member's)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().clone()
    if isinstance(obj, dict):
        return {k: owned(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(owned(v) for v in obj)
    return obj


def _failure(paths: RunPaths, exc: Exception) -> str:
    """One line on a member that failed: the error, and its files where the message does
    not name them."""
    text = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    if not isinstance(exc, RecordsError) and str(paths.records) not in text:
        text += f" (run {paths.records}, checkpoint {paths.checkpoint})"
    return text


def check_members(configs: Sequence[RunConfig]) -> None:
    """One population trains one learner configuration at one precision."""
    bad = [c for c in configs if c.trainer != "population"]
    if bad:
        raise ValueError(
            f"{bad[0].variant} seed {bad[0].seed} has trainer={bad[0].trainer!r}; a "
            "population trains configs with trainer='population' only."
        )
    kinds = {(c.td3, c.dtype) for c in configs}
    if len(kinds) > 1:
        raise ValueError(
            "a population's members share one TD3 config and dtype (their networks are "
            f"stacked); got {len(kinds)} different ones: split them into populations."
        )


class Population:
    """Trainers stepped in lockstep, their learners one :class:`StackedTD3`.

    Every trainer must own its torch stream (:meth:`rl.trainer_base.TrainerBase.own_torch_stream`)
    and be inside an episode (``begin_episode`` called).
    """

    def __init__(self, trainers: Sequence[Trainer], dtype: str) -> None:
        self.trainers, self.dtype = list(trainers), dtype
        self.stack = self._restack()

    def _restack(self) -> StackedTD3 | None:
        if not self.trainers:
            return None
        gens = [t.torch_gen for t in self.trainers]
        if any(g is None for g in gens):
            raise ValueError("a population member must own its torch stream (own_torch_stream).")
        return StackedTD3([t.agent for t in self.trainers], gens, self.dtype)  # type: ignore[arg-type]

    def step(self) -> list[int]:
        """One environment step of every member, then one stacked update of those past
        their warm-up; returns the slots whose episode ended (``end_episode`` is theirs
        to call)."""
        assert self.stack is not None, "an empty population has nothing to step"
        learners = [i for i, t in enumerate(self.trainers) if t.acts_with_learner]
        policy = self.stack.act(learners, [self.trainers[i].observation for i in learners])
        ended = [t.env_step(policy.get(i)) for i, t in enumerate(self.trainers)]
        self.stack.update([t.batch() for t in self.trainers])
        return [i for i, end in enumerate(ended) if end]

    def state(self, slot: int) -> dict[str, Any]:
        """The member's checkpoint state: a single run's, its tensors its own."""
        assert self.stack is not None
        self.stack.export(slot)
        return owned(self.trainers[slot].state())

    def replace(self, leaving: Sequence[int], joining: Sequence[Trainer]) -> None:
        """Members at ``leaving`` go, ``joining`` ones come (at the end); the stack is
        rebuilt from every member's own state (no number changes)."""
        if self.stack is not None:
            for slot in range(len(self.trainers)):
                self.stack.export(slot)
        gone = set(leaving)
        self.trainers = [t for i, t in enumerate(self.trainers) if i not in gone] + list(joining)
        self.stack = self._restack()


def run_population(
    configs: Sequence[RunConfig],
    stop: StopRule,
    paths: Sequence[RunPaths],
    members: int = 8,
    checkpoint_seconds: float = 60.0,
    on_episode: Callable[[int, dict[str, Any]], None] | None = None,
    threads: int | None = 1,
    flush_denormal: bool = False,
    allow_mixed: bool = False,
) -> tuple[dict[int, list[dict[str, Any]]], dict[int, str]]:
    """Train (or resume) every run until ``stop`` holds, at most ``members`` at a time.

    Returns the records of every run that finished, by its index in ``configs``, and a
    one-line reason for every run that could not start or go on (its records belong to
    another config or break the invariant, or an episode recomputed after its checkpoint
    differs from its record; see :class:`rl.book.RunBook`); those do not stop the others.
    ``on_episode(index, record)`` is called for every episode kept. ``threads``,
    ``flush_denormal`` and ``allow_mixed`` are as in :func:`rl.runner.run`.
    """
    check_members(configs)
    if len(paths) != len(configs):
        raise ValueError(f"{len(configs)} configs but {len(paths)} paths.")
    if members < 1:
        raise ValueError(f"members must be a positive integer; got {members}.")
    if threads is not None:
        torch.set_num_threads(threads)
    if flush_denormal:
        torch.set_flush_denormal(True)
    keep_freed_memory()
    queue = list(range(len(configs)))
    done: dict[int, list[dict[str, Any]]] = {}
    failed: dict[int, str] = {}
    active: list[_Member] = []

    def admit() -> list[Trainer]:
        joining = []
        while queue and len(active) < members:
            i = queue.pop(0)
            lock = contextlib.ExitStack()
            try:
                lock.enter_context(run_lock(paths[i].records))
                book = RunBook(configs[i], stop, paths[i], checkpoint_seconds, allow_mixed)
                lock.callback(book.close)
                if book.finished:
                    done[i] = book.records
                    lock.close()
                    continue
                trainer = Trainer(configs[i])
                trainer.own_torch_stream()
                book.start(trainer)
            except Exception as exc:  # noqa: BLE001 - whatever it is, it alone fails
                lock.close()
                failed[i] = _failure(paths[i], exc)
                continue
            trainer.begin_episode()
            active.append(_Member(i, trainer, book, lock))
            joining.append(trainer)
        return joining

    with stop_cleanly():  # SIGTERM stops it as Ctrl-C does: every file closed
        pop = Population(admit(), configs[0].dtype if configs else "float32")
        try:
            while active:
                leaving = []
                for slot in pop.step():
                    m = active[slot]
                    try:
                        rec = m.book.add(m.trainer.end_episode())
                        if on_episode is not None:
                            on_episode(m.index, rec)
                        if m.book.checkpoint_due():
                            m.book.save(pop.state(slot))
                    except Exception as exc:  # noqa: BLE001 - a recomputed episode differs,
                        # its file was replaced by another or cannot be written, its checkpoint
                        # could not be written: whatever it is, it alone stops
                        failed[m.index] = _failure(paths[m.index], exc)
                        leaving.append(slot)
                        continue
                    if m.book.finished:
                        leaving.append(slot)
                    else:
                        m.trainer.begin_episode()
                if leaving:
                    for slot in reversed(leaving):
                        m = active.pop(slot)
                        m.book.close()
                        m.lock.close()
                        if m.index not in failed:
                            done[m.index] = m.book.records
                    pop.replace(leaving, admit())
        finally:
            for m in active:  # interrupted: every file closed, every lock released
                m.book.close()
                m.lock.close()
    return done, failed
