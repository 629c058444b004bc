"""Peak memory of a population of 16 LfD+SSA+RL runs with full replay buffers.

LfD keeps two buffers per run (the main one and the demonstrations), each of the paper's
capacity, 1,000,000 transitions of 17 float32 numbers (obs 6, action 2, reward,
next obs 6, terminated, truncated): 68 MB each, 136 MB per run. The benchmark fills
every buffer (so that every page is touched), runs lockstep updates drawing from them, and
prints the process's peak resident memory next to what the buffers alone take.

Run: python benchmarks/population_memory.py [--size 16] [--dtype float32] [--steps 20]
"""

from __future__ import annotations

import argparse
import resource

import numpy as np
import torch

from rl.config import RunConfig
from rl.population import Population
from rl.processes import keep_freed_memory
from rl.runner import Trainer


def main(size: int = 16, dtype: str = "float32", steps: int = 20) -> dict[str, float]:
    torch.set_num_threads(1)
    keep_freed_memory()  # as rl.population.run_population does: freed memory is kept
    trainers = []
    for seed in range(size):
        cfg = RunConfig(variant="LfD+SSA+RL", seed=seed, trainer="population", dtype=dtype)
        t = Trainer(cfg)
        t.own_torch_stream()
        rng = np.random.default_rng(seed)
        for buf in (t.buffer, t.demo):
            assert buf is not None
            for name in buf._FIELDS:
                getattr(buf, name)[:] = rng.standard_normal(getattr(buf, name).shape)
            buf.size = buf.capacity  # full: every update samples from a million
        t.begin_episode()
        trainers.append(t)
    pop = Population(trainers, dtype)
    for _ in range(steps):
        for slot in pop.step():
            pop.trainers[slot].end_episode()
            pop.trainers[slot].begin_episode()
    buffers = sum(
        getattr(b, f).nbytes for t in trainers for b in (t.buffer, t.demo) if b is not None
        for f in b._FIELDS
    )  # fmt: skip
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # kB on Linux
    out = {"members": size, "buffers_GiB": buffers / 2**30, "peak_GiB": peak / 2**30}
    print(
        f"population of {size} LfD+SSA+RL runs ({dtype}), full buffers: the buffers take "
        f"{out['buffers_GiB']:.2f} GiB, the process's peak resident memory is "
        f"{out['peak_GiB']:.2f} GiB"
    )
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=16)
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    main(args.size, args.dtype, args.steps)
