"""Environment steps per second of SSA+RL training, ours next to stable-baselines3's TD3.

Both train TD3 with the paper's sizes (actor and twin critics 256-256, batch 256, one
update per environment step once the buffer holds more than 1024 transitions, policy
delay 2, target noise 0.2 clipped at 0.5, Gaussian exploration noise 0.4 of the range)
on the same environment: ``ClusteredDynamic-v0`` behind the compiled SSA filter
(``envs.SafetyFilterWrapper``), in the same process, one torch thread each, float32.
The rate counts the learning phase only (after the 1024 warm-up steps). For ours, the
share of each step spent in the filter, the environment and the update is measured by
timing those calls.

Run: python benchmarks/train_speed.py [--steps 3000] [--repeats 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from rl.config import RunConfig, TD3Config
from rl.runner import Trainer

WARMUP = 1024


class Timer:
    """Wraps a callable and adds its wall time to ``total``."""

    def __init__(self, fn):  # type: ignore[no-untyped-def]
        self.fn, self.total = fn, 0.0

    def __call__(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.total += time.perf_counter() - start


def ours(steps: int, seed: int = 0) -> dict[str, float]:
    cfg = RunConfig(variant="SSA+RL", seed=seed, td3=TD3Config(learning_starts=WARMUP))
    trainer = Trainer(cfg)
    while trainer.total_steps < WARMUP:
        trainer.run_episode()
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


def main(steps: int = 3000, repeats: int = 2) -> list[tuple[str, float, float]]:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the sweep workers run; undone below
    try:
        return _measure(steps, repeats)
    finally:
        torch.set_flush_denormal(False)


def _measure(steps: int, repeats: int) -> list[tuple[str, float, float]]:
    runs: dict[str, list[dict[str, float]]] = {"ours": [], "sb3": []}
    for r in range(repeats):  # interleaved, so drift of the machine hits both
        runs["ours"].append(ours(steps, seed=r))
        try:
            runs["sb3"].append(sb3(steps, seed=r))
        except ImportError:
            print("stable-baselines3 is not installed (pip install stable-baselines3): row skipped")
    ours_rate = float(np.median([x["steps_per_s"] for x in runs["ours"]]))
    rows = [("safefilter rl (SSA+RL)", ours_rate, 1.0)]
    if runs["sb3"]:
        sb3_rate = float(np.median([x["steps_per_s"] for x in runs["sb3"]]))
        rows.append(("stable-baselines3 TD3 (same env, filter)", sb3_rate, sb3_rate / ours_rate))
    print(f"\nSSA+RL training, {steps} learning steps per run, median of {repeats} runs\n")
    print("| trainer | env steps per second | vs ours |")
    print("| --- | ---: | ---: |")
    for name, rate, rel in rows:
        print(f"| {name} | {rate:.1f} | {rel:.2f}x |")
    shares = {
        k: float(np.median([x[k] for x in runs["ours"]])) for k in ("filter", "env", "update")
    }
    rest = 1.0 - sum(shares.values())
    print("\nShare of our step: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in shares.items())
          + f", the rest (policy, buffers, Python) {100 * rest:.1f}%")  # fmt: skip
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3000, help="learning steps per run")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each trainer")
    args = parser.parse_args()
    main(args.steps, args.repeats)
