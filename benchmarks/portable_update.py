"""Where the portable population's update spends its time: each C kernel's share of one
stacked TD3 update, against float32 autograd on the same stack (the naive way), in the
same process.

P SSA+RL members (``rl.population``, the portable precision, one thread) step past their
warm-up; then the same stacked batches are updated ``--updates`` times (an even number:
the actor steps every second update), every call into ``rl/csrc/portable.c`` timed. Prints
the update's median milliseconds, each kernel's milliseconds per update (by its first
argument: the slots it ran on, or how many numbers), the rest (Python and torch's glue),
and the same update of a float32 stack built from the same members (``rl.stacked`` with
torch's kernels and autograd).

Run: python benchmarks/portable_update.py [--members 8] [--updates 40]
"""

from __future__ import annotations

import argparse
import collections
import copy
import time
from typing import Any

import numpy as np
import torch
from train_speed import warmed_population  # the benchmark beside this one

from rl import portable
from rl.population import Population
from rl.processes import keep_freed_memory
from rl.stacked import StackedTD3

WARMUP = 1024


class Timed:
    """The portable library with every call's wall time added up, by (name, slots)."""

    def __init__(self, lib: Any) -> None:
        self.lib = lib
        self.total: collections.defaultdict[tuple[str, int], float] = collections.defaultdict(float)

    def __getattr__(self, name: str) -> Any:
        fn = getattr(self.lib, name)

        def timed(*args: Any) -> Any:
            start = time.perf_counter()
            out = fn(*args)
            self.total[(name, args[0] if isinstance(args[0], int) else 0)] += (
                time.perf_counter() - start
            )
            return out

        return timed


def population(members: int) -> Population:
    """``members`` portable SSA+RL runs, every one past its warm-up."""
    return warmed_population(members, "portable", warmup=WARMUP)


def median_ms(stack: StackedTD3, batches: list[Any], updates: int) -> float:
    """Median milliseconds of an update, over pairs (a critic-only and an actor update)."""
    times = []
    for _ in range(updates // 2):
        start = time.perf_counter()
        stack.update(batches)
        stack.update(batches)
        times.append((time.perf_counter() - start) / 2)
    return float(np.median(times)) * 1e3


def main(members: int = 8, updates: int = 40) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    keep_freed_memory()
    torch.set_flush_denormal(True)  # as the sweep's workers run; undone below
    try:
        _measure(members, updates + updates % 2)
    finally:
        torch.set_flush_denormal(False)
        torch.set_num_threads(threads)


def _measure(members: int, updates: int) -> None:
    pop = population(members)
    stack = pop.stack
    assert stack is not None
    batches = [t.batch() for t in pop.trainers]
    naive = StackedTD3(
        [copy.deepcopy(t.agent) for t in pop.trainers],
        [torch.Generator().manual_seed(t.cfg.seed) for t in pop.trainers],
        "float32",
    )  # fmt: skip
    stack.update(batches)
    naive.update(batches)
    ours = median_ms(stack, batches, updates)
    theirs = median_ms(naive, batches, updates)
    real, timed = portable.library, Timed(portable.library())
    portable.library = lambda: timed  # type: ignore[assignment, return-value]
    try:
        start = time.perf_counter()
        for _ in range(updates):
            stack.update(batches)
        per_update = (time.perf_counter() - start) / updates * 1e3
    finally:
        portable.library = real  # type: ignore[assignment]
    print(f"P={members}, one thread, {updates} updates of the same batches")
    print(f"portable update {ours:.2f} ms median; float32 autograd on the same stack")
    print(f"{theirs:.2f} ms ({theirs / ours:.2f}x); timed call by call: {per_update:.2f} ms\n")
    print("| kernel | slots (or numbers) | ms per update | share |")
    print("| --- | ---: | ---: | ---: |")
    kernels = 0.0
    for (name, slots), total in sorted(timed.total.items(), key=lambda kv: -kv[1]):
        ms = total / updates * 1e3
        kernels += ms
        print(f"| {name} | {slots} | {ms:.3f} | {ms / per_update:.1%} |")
    rest = per_update - kernels
    print(f"| the rest (Python, torch's glue) | | {rest:.3f} | {rest / per_update:.1%} |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=8, help="population size (default 8)")
    parser.add_argument("--updates", type=int, default=40, help="updates timed (default 40)")
    args = parser.parse_args()
    main(args.members, args.updates)
