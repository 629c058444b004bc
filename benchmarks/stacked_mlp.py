"""The population's stacked MLP, forward and backward: the fused bfloat16 kernels against
autograd (the naive way), eager and with ``torch.compile``, in the same process.

One stacked twin critic of P members (S = 2P slots, the paper's sizes: inputs 8, two
hidden layers of 256, one output, batch 256), the pass a critic update makes: forward,
then the gradients of every parameter (and of the input). Rows: float32 autograd
(``torch.baddbmm`` per layer, as ``rl.stacked`` runs float32); bfloat16 autograd (the
hidden layers' weights and activations cast to bfloat16, the output layer float32: what
``rl.stacked`` did before ``rl.fused``); each of those under ``torch.compile`` (inductor,
CPU; compilation not counted: three warm-up passes); and ``rl.fused.mlp``, and on a CPU
where torch has no oneDNN bfloat16 (``rl.fused.native_bf16``) also ``rl.fused.mlp`` with
torch's own bfloat16 bmm in place of ``rl.fused.bmm16``'s float32 way. One thread;
prints the median milliseconds per member and the ratio to float32 eager.

Run: python benchmarks/stacked_mlp.py [--members 8] [--passes 20]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

import rl.fused as fused
from rl.processes import keep_freed_memory

Layers = list[tuple[torch.Tensor, torch.Tensor]]


def float32_mlp(layers: Layers, x: torch.Tensor) -> torch.Tensor:
    for w, b in layers[:-1]:
        x = torch.relu(torch.baddbmm(b, x, w))
    w, b = layers[-1]
    return torch.baddbmm(b, x, w)


def bfloat16_mlp(layers: Layers, x: torch.Tensor) -> torch.Tensor:
    """The naive bfloat16 MLP: casts, a ReLU per layer, the output layer in float32."""
    h = x.to(torch.bfloat16)
    for w, b in layers[:-1]:
        h = torch.relu(torch.baddbmm(b.to(torch.bfloat16), h, w.to(torch.bfloat16)))
    w, b = layers[-1]
    return torch.baddbmm(b, h.float(), w)


def _critic(slots: int, seed: int = 0) -> tuple[Layers, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sizes = [(8, 256), (256, 256), (256, 1)]
    layers = [
        (
            (torch.randn(slots, i, o, generator=g) / i**0.5).requires_grad_(True),
            (torch.randn(slots, 1, o, generator=g) * 0.1).requires_grad_(True),
        )
        for i, o in sizes
    ]
    return layers, torch.randn(slots, 256, 8, generator=g).requires_grad_(True)


def _time(step: Callable[[], None], passes: int) -> float:
    for _ in range(3):  # warm-up (and compilation)
        step()
    times = []
    for _ in range(passes):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main(members: int = 8, passes: int = 20) -> list[tuple[str, float, float]]:
    torch.set_num_threads(1)
    keep_freed_memory()  # as the population trainer runs
    torch._dynamo.config.cache_size_limit = 64  # type: ignore[attr-defined]
    layers, x = _critic(2 * members)
    leaves = [x, *[t for wb in layers for t in wb]]

    def autograd_step(fn: Callable[[Layers, torch.Tensor], torch.Tensor]) -> Callable[[], None]:
        return lambda: torch.autograd.grad(fn(layers, x).sum(), leaves) and None

    w16 = layers[1][0].detach().to(torch.bfloat16).requires_grad_(True)
    fused_leaves = [x, layers[0][0], layers[0][1], w16, layers[1][1], *layers[2]]

    def fused_step() -> None:
        # as rl.stacked keeps it: the bfloat16 copy is Adam's to write, not cast per pass
        torch.autograd.grad(fused.mlp(layers, w16, x).sum(), fused_leaves)

    rows = [
        ("float32, autograd", _time(autograd_step(float32_mlp), passes)),
        ("float32, autograd, torch.compile",
         _time(autograd_step(torch.compile(float32_mlp, dynamic=False)), passes)),
        ("bfloat16, autograd", _time(autograd_step(bfloat16_mlp), passes)),
        ("bfloat16, autograd, torch.compile",
         _time(autograd_step(torch.compile(bfloat16_mlp, dynamic=False)), passes)),
        ("bfloat16, rl.fused (C glue)", _time(fused_step, passes)),
    ]  # fmt: skip
    if not fused.native_bf16():  # bmm16 takes float32's matmul here: and torch's own?
        real = fused.native_bf16
        fused.native_bf16 = lambda: True  # type: ignore[assignment]
        try:
            rows.append(("bfloat16, rl.fused, torch's own bfloat16 bmm", _time(fused_step, passes)))
        finally:
            fused.native_bf16 = real
    base = rows[0][1]
    out = [(name, 1e3 * t / members, base / t) for name, t in rows]
    way = "oneDNN" if fused.native_bf16() else "float32's matmul (rl.fused.bmm16)"
    print(f"\nStacked critic of P = {members} (S = {2 * members} slots), forward and "
          f"backward, ms per member (median of {passes}); this CPU: "
          f"{torch.backends.cpu.get_cpu_capability()}, bfloat16 matmuls by {way}\n")  # fmt: skip
    print("| MLP | ms per member | speed vs float32 autograd |")
    print("| --- | ---: | ---: |")
    for name, ms, speed in out:
        print(f"| {name} | {ms:.3f} | {speed:.2f}x |")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--members", type=int, default=8)
    parser.add_argument("--passes", type=int, default=20)
    args = parser.parse_args()
    main(args.members, args.passes)
