"""``torch.compile`` against eager for the population's update, in the same process.

Times one stacked TD3 update (``rl.stacked.StackedTD3.update``) of P members, eager and
with ``torch.compile`` (inductor, CPU) applied to the stacked MLP forward
(``rl.stacked.mlp_forward``), in float32 and bfloat16, one thread; prints the median
milliseconds per member-update and the ratio. Compilation time is not counted (three
warm-up updates first).

Run: python benchmarks/stacked_compile.py [--members 8] [--updates 20]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import rl.stacked as stacked
from rl.config import TD3Config
from rl.stacked import StackedTD3
from rl.td3 import TD3, Batch


def _batches(members: int, count: int) -> list[list[Batch]]:
    g = torch.Generator().manual_seed(0)

    def one() -> Batch:
        return Batch(
            torch.randn(256, 6, generator=g), torch.rand(256, 2, generator=g) * 2 - 1,
            torch.randn(256, 1, generator=g), torch.randn(256, 6, generator=g),
            (torch.rand(256, 1, generator=g) < 0.05).float(),
        )  # fmt: skip

    return [[one() for _ in range(members)] for _ in range(count)]


def _time(members: int, dtype: str, updates: int) -> float:
    agents, gens = [], []
    for seed in range(members):
        torch.manual_seed(seed)
        agents.append(TD3(6, 2, TD3Config(), action_scale=0.005))
        gens.append(torch.Generator().manual_seed(seed))
    stack = StackedTD3(agents, gens, dtype)
    batches = _batches(members, updates + 3)
    for b in batches[:3]:  # warm-up (and compilation)
        stack.update(b)
    times = []
    for b in batches[3:]:
        start = time.perf_counter()
        stack.update(b)
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)) / members


def main(members: int = 8, updates: int = 20) -> list[tuple[str, float, float, float]]:
    torch.set_num_threads(1)
    # one graph per shape and grad mode (actor, critic, one head, targets): room for all
    torch._dynamo.config.cache_size_limit = 64  # type: ignore[attr-defined]
    eager_forward = stacked.mlp_forward
    rows = []
    for dtype in ("float32", "bfloat16"):
        eager = _time(members, dtype, updates)
        stacked.mlp_forward = torch.compile(eager_forward, dynamic=False)
        try:
            compiled = _time(members, dtype, updates)
        finally:
            stacked.mlp_forward = eager_forward
        rows.append((dtype, eager, compiled, compiled / eager))
    print(f"\nStacked TD3 update, P = {members}, ms per member-update (median of {updates})\n")
    print("| dtype | eager | torch.compile | compiled / eager |")
    print("| --- | ---: | ---: | ---: |")
    for dtype, e, c, r in rows:
        print(f"| {dtype} | {e:.2f} | {c:.2f} | {r:.2f}x |")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--members", type=int, default=8)
    parser.add_argument("--updates", type=int, default=20)
    args = parser.parse_args()
    main(args.members, args.updates)
