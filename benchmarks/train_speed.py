"""Environment steps per second per core of SSA+RL training: the single-run trainer, the
population trainer (P runs in one process, networks stacked) and stable-baselines3's TD3.

Both train TD3 with the paper's sizes (actor and twin critics 256-256, batch 256, one
update per environment step once the buffer holds more than 1024 transitions, policy
delay 2, target noise 0.2 clipped at 0.5, Gaussian exploration noise 0.4 of the range)
on the same environment: ``ClusteredDynamic-v0`` behind the compiled SSA filter
(``envs.SafetyFilterWrapper``), in the same process, one torch thread each, float32.
The rate counts the learning phase only (after the 1024 warm-up steps). For ours, the
share of each step spent in the filter, the environment and the update is measured by
timing those calls, and the update's matmul FLOPs (torch's ``FlopCounterMode``) over its
time give its rate beside a lone 256x256 float32 matmul's: how far a faster kernel could
take it. The population (``rl.population``) trains P SSA+RL runs (seeds 0..P-1) in one
process on one core; its rate counts every member's steps, and its update's rate (the
same matmul FLOPs per member as the single run's, over the stacked update's time) is
printed beside this core's float32 peak, measured by a loop of independent AVX fused
multiply-adds (the roofline's compute roof: the update's matmuls are compute-bound) after
every row, as the rows are interleaved: the median of those (a shared machine's speed
moves by a fifth from minute to minute; a peak taken once, at the end, set rows timed in
one minute against the core's speed in another).

The script re-starts itself with glibc's malloc on transparent huge pages
(``rl.processes.HUGE_PAGES``), as the sweep's worker processes run.

Run: python benchmarks/train_speed.py [--steps 3000] [--repeats 2] [--sizes 2 8 16]
[--dtypes portable float32 bfloat16]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from rl.config import RunConfig, TD3Config
from rl.population import Population
from rl.processes import keep_freed_memory
from rl.runner import Trainer

WARMUP = 1024


class Timer:
    """Wraps a callable and adds its wall time to ``total``."""

    def __init__(self, fn):  # type: ignore[no-untyped-def]
        self.fn, self.total, self.calls = fn, 0.0, 0

    def __call__(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        self.calls += 1
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.total += time.perf_counter() - start


def update_flops(trainer: Trainer) -> float:
    """Matmul FLOPs of one TD3 update, forward and backward, as torch's FlopCounterMode
    counts them (the actor's step at its share, 1 / policy_delay)."""
    from torch.utils.flop_counter import FlopCounterMode

    delay = trainer.cfg.td3.policy_delay
    with FlopCounterMode(display=False) as counter:
        for _ in range(delay):
            trainer.update()
    return counter.get_total_flops() / delay


def matmul_gflops(n: int = 256, repeats: int = 200) -> float:
    """GFLOP/s of a lone n x n by n x n float32 matmul on this thread (median of 5)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    rates = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(repeats):
            a @ b
        rates.append(2 * n**3 * repeats / (time.perf_counter() - start) / 1e9)
    return float(np.median(rates))


_PEAK_C = """
#include <immintrin.h>
#include <stdint.h>
float fma_loop(int64_t n) { /* 12 independent chains of 8-lane FMAs: the FMA units' peak */
    __m256 a[12];
    const __m256 m = _mm256_set1_ps(0.999999f), c = _mm256_set1_ps(1e-6f);
    for (int i = 0; i < 12; ++i) a[i] = _mm256_set1_ps(1.0f + i);
    for (int64_t k = 0; k < n; ++k)
#pragma GCC unroll 12
        for (int i = 0; i < 12; ++i) a[i] = _mm256_fmadd_ps(a[i], m, c);
    float s = 0;
    for (int i = 0; i < 12; ++i) s += a[i][0];
    return s;
}
"""


def fma_peak_gflops(seconds: float = 0.3) -> float:
    """This core's float32 peak (GFLOP/s), measured: 8-lane FMAs on 12 independent chains
    (two FMA units of 4-cycle latency are kept busy), the best of 5 runs. AVX2 and FMA
    are needed; 0.0 where the CPU lacks them."""
    import ctypes

    from safefilter.cache import build_library

    flags = open("/proc/cpuinfo").read() if sys.platform == "linux" else ""
    if " fma " not in flags or " avx2 " not in flags:
        return 0.0
    path, _ = build_library(_PEAK_C, flags=("-O3", "-mavx2", "-mfma", "-shared", "-fPIC"))
    loop = ctypes.CDLL(str(path)).fma_loop
    loop.argtypes, loop.restype = [ctypes.c_int64], ctypes.c_float
    n, best = 1_000_000, 0.0
    for _ in range(5):
        start = time.perf_counter()
        loop(n)
        elapsed = time.perf_counter() - start
        best = max(best, 12 * 8 * 2 * n / elapsed / 1e9)
        n = max(n, int(n * seconds / max(elapsed, 1e-6)))
    return best


def ours(steps: int, seed: int = 0) -> dict[str, float]:
    cfg = RunConfig(variant="SSA+RL", seed=seed, td3=TD3Config(learning_starts=WARMUP))
    trainer = Trainer(cfg)
    while trainer.total_steps < WARMUP:
        trainer.run_episode()
    flops = update_flops(trainer)
    wrapper = trainer.env
    filt = Timer(wrapper.filter)
    wrapper.filter = filt
    world = wrapper.unwrapped.world
    env_step = Timer(world.step)
    world.step = env_step
    update = Timer(trainer.update)
    trainer.update = update
    start_steps, start = trainer.total_steps, time.perf_counter()
    while trainer.total_steps - start_steps < steps:
        trainer.run_episode()
    elapsed = time.perf_counter() - start
    n = trainer.total_steps - start_steps
    return {
        "steps_per_s": n / elapsed,
        "filter": filt.total / elapsed,
        "env": env_step.total / elapsed,
        "update": update.total / elapsed,
        "steps": n,
        "update_mflop": flops / 1e6,
        "update_gflops": flops * update.calls / update.total / 1e9,
    }


def advance(pop: Population, steps: int) -> None:
    """``steps`` lockstep steps of ``pop``, each ended episode recorded and the next begun."""
    for _ in range(steps):
        for slot in pop.step():
            pop.trainers[slot].end_episode()
            pop.trainers[slot].begin_episode()


def warmed_population(size: int, dtype: str, seed: int = 0, warmup: int = WARMUP) -> Population:
    """``size`` SSA+RL runs (seeds ``seed``..) as one population, every member past its
    warm-up of ``warmup`` steps."""
    td3 = TD3Config(learning_starts=warmup)
    trainers = []
    for s in range(seed, seed + size):
        cfg = RunConfig(variant="SSA+RL", seed=s, td3=td3, trainer="population", dtype=dtype)
        t = Trainer(cfg)
        t.own_torch_stream()
        t.begin_episode()
        trainers.append(t)
    pop = Population(trainers, dtype)
    advance(pop, warmup + 1)
    return pop


def population(size: int, dtype: str, steps: int, seed: int = 0) -> dict[str, float]:
    """``steps`` lockstep steps of a population of ``size`` SSA+RL runs, after warm-up."""
    pop = warmed_population(size, dtype, seed)
    assert pop.stack is not None
    update = Timer(pop.stack.update)
    pop.stack.update = update  # type: ignore[method-assign]
    start = time.perf_counter()
    advance(pop, steps)
    elapsed = time.perf_counter() - start
    return {
        "steps_per_s": size * steps / elapsed,
        "steps": size * steps,
        "update_s": update.total / max(update.calls, 1),
    }


def sb3(steps: int, seed: int = 0) -> dict[str, float]:
    import gymnasium as gym
    from stable_baselines3 import TD3 as SB3TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    import envs
    from rl.variants import make_filter

    env = envs.SafetyFilterWrapper(gym.make("ClusteredDynamic-v0"), make_filter("ssa"))

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.start = None

        def _on_step(self) -> bool:
            if self.num_timesteps == WARMUP + 1:
                self.start = time.perf_counter()
            return True

    model = SB3TD3(
        "MlpPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=1_000_000,
        learning_starts=WARMUP,
        batch_size=256,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        action_noise=NormalActionNoise(np.zeros(2), np.full(2, 0.4)),  # in [-1, 1] units
        policy_kwargs={"net_arch": [256, 256]},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    clock = Clock()
    model.learn(total_timesteps=WARMUP + 1 + steps, callback=clock)
    elapsed = time.perf_counter() - clock.start
    return {"steps_per_s": steps / elapsed, "steps": steps}


def main(
    steps: int = 3000,
    repeats: int = 2,
    sizes: tuple[int, ...] = (2, 8, 16),
    dtypes: tuple[str, ...] = ("float32", "bfloat16"),
) -> list[tuple[str, float, float]]:
    torch.set_num_threads(1)
    keep_freed_memory()  # as rl.population.run_population does (the single run: no effect)
    torch.set_flush_denormal(True)  # as the sweep workers run; undone below
    try:
        return _measure(steps, repeats, sizes, dtypes)
    finally:
        torch.set_flush_denormal(False)


def _measure(
    steps: int, repeats: int, sizes: tuple[int, ...], dtypes: tuple[str, ...]
) -> list[tuple[str, float, float]]:
    pops = [(p, d) for p in sizes for d in dtypes]
    runs: dict[str, list[dict[str, float]]] = {"ours": [], "sb3": []}
    runs |= {f"pop{p}-{d}": [] for p, d in pops}
    peaks: list[float] = []  # the core's peak beside every row, as the machine was then
    for r in range(repeats):  # interleaved, so drift of the machine hits every row
        runs["ours"].append(ours(steps, seed=r))
        peaks.append(fma_peak_gflops(0.1))
        for p, d in pops:  # a population's steps are P times as many: as long a run
            runs[f"pop{p}-{d}"].append(population(p, d, max(1, steps // p), seed=r))
            peaks.append(fma_peak_gflops(0.1))
        try:
            runs["sb3"].append(sb3(steps, seed=r))
        except ImportError:
            print("stable-baselines3 is not installed (pip install stable-baselines3): row skipped")

    def rate(key: str) -> float:
        return float(np.median([x["steps_per_s"] for x in runs[key]]))

    ours_rate = rate("ours")
    rows = [("single-run Trainer, float32 (SSA+RL)", ours_rate, 1.0)]
    for p, d in pops:
        rows.append(
            (f"population P={p}, {d}", rate(f"pop{p}-{d}"), rate(f"pop{p}-{d}") / ours_rate)
        )
    if runs["sb3"]:
        rows.append(
            ("stable-baselines3 TD3 (same env, filter)", rate("sb3"), rate("sb3") / ours_rate)
        )
    print(f"\nSSA+RL training, about {steps} learning steps per row and repeat, one core, "
          f"median of {repeats}\n")  # fmt: skip
    print("| trainer | env steps per second per core | vs single |")
    print("| --- | ---: | ---: |")
    for name, r, rel in rows:
        print(f"| {name} | {r:.1f} | {rel:.2f}x |")
    shares = {
        k: float(np.median([x[k] for x in runs["ours"]])) for k in ("filter", "env", "update")
    }
    rest = 1.0 - sum(shares.values())
    print("\nShare of the single run's step: "
          + ", ".join(f"{k} {100 * v:.1f}%" for k, v in shares.items())
          + f", the rest (policy, buffers, Python) {100 * rest:.1f}%")  # fmt: skip
    mflop, gflops = (float(np.median([x[k] for x in runs["ours"]]))
                     for k in ("update_mflop", "update_gflops"))  # fmt: skip
    peak = float(np.median(peaks))
    print(f"The single run's update: {mflop:.0f} MFLOP of matmuls (torch's FlopCounterMode), "
          f"done at {gflops:.1f} GFLOP/s; a lone 256x256 by 256x256 float32 matmul runs at "
          f"{matmul_gflops():.1f} GFLOP/s on this core")  # fmt: skip
    roof = (
        f"{peak:.1f} GFLOP/s (measured after every row: 8-lane FMAs, 12 chains; the median "
        f"of {len(peaks)}, {min(peaks):.1f} to {max(peaks):.1f})"
        if peak
        else "not measured"
    )
    print(f"\nRoofline: this core's float32 peak is {roof}; the update's matmuls are "
          "compute-bound (256x256 weights, batch 256)\n")  # fmt: skip
    print("| update | ms per stacked update | GFLOP/s | of the peak |")
    print("| --- | ---: | ---: | ---: |")
    share = (lambda g: f"{100 * g / peak:.0f}%") if peak else (lambda g: "-")
    print(f"| single run (1 member) | {1e3 * mflop / gflops / 1e3:.1f} | {gflops:.1f} | "
          f"{share(gflops)} |")  # fmt: skip
    for p, d in pops:
        t = float(np.median([x["update_s"] for x in runs[f"pop{p}-{d}"]]))
        g = p * mflop / 1e3 / t
        print(f"| population P={p}, {d} | {1e3 * t:.1f} | {g:.1f} | {share(g)} |")
    return rows


if __name__ == "__main__":
    import os

    from rl.processes import with_huge_pages

    if sys.platform.startswith("linux") and "hugetlb" not in os.environ.get("GLIBC_TUNABLES", ""):
        os.execve(sys.executable, [sys.executable, *sys.argv], with_huge_pages(dict(os.environ)))
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3000, help="learning steps per row")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each row")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2, 8, 16], help="population sizes")
    parser.add_argument(
        "--dtypes",
        nargs="+",
        choices=("portable", "float32", "bfloat16"),
        default=None,
        help="the populations' precisions (default: portable and float32, and bfloat16 where "
        "the CPU multiplies it natively: it crawls on CPUs with AVX2 only)",
    )
    args = parser.parse_args()
    if args.dtypes is None:
        from rl.fused import native_bf16

        args.dtypes = ["portable", "float32"] + (["bfloat16"] if native_bf16() else [])
    main(args.steps, args.repeats, tuple(args.sizes), tuple(args.dtypes))
