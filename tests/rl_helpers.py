"""Small configurations that train in seconds, for the rl tests."""

from rl.config import RunConfig, TD3Config

TINY_TD3 = TD3Config(hidden=32, batch_size=32, learning_starts=64, buffer_size=20_000)


def tiny(variant: str, seed: int = 0, steps: int = 60) -> RunConfig:
    return RunConfig(
        variant=variant, seed=seed, td3=TINY_TD3, max_episode_steps=steps, rnd_hidden=16, rnd_out=8
    )


def learners(n, cfg):
    """n TD3 learners of ``cfg`` seeded 0..n-1 (action scale 0.005), and a torch
    generator each: the members of a stacked-learner test."""
    import torch

    from rl.td3 import TD3

    agents, gens = [], []
    for seed in range(n):
        torch.manual_seed(seed)
        agents.append(TD3(6, 2, cfg, action_scale=0.005))
        gens.append(torch.Generator().manual_seed(seed))
    return agents, gens


def learner_batch(seed, k, n=64):
    """Member ``seed``'s k-th batch of n random transitions."""
    import torch

    from rl.td3 import Batch

    g = torch.Generator().manual_seed(100 * seed + k)
    return Batch(
        torch.randn(n, 6, generator=g),
        torch.rand(n, 2, generator=g) * 2 - 1,
        torch.randn(n, 1, generator=g),
        torch.randn(n, 6, generator=g),
        (torch.rand(n, 1, generator=g) < 0.1).float(),
    )


def all_weights(agent):
    """Every weight of a learner's four networks, as one vector."""
    import torch

    nets = (agent.actor, agent.critic, agent.actor_target, agent.critic_target)
    return torch.cat([p.detach().flatten() for net in nets for p in net.parameters()])


def job_ok(value):
    """A sweep job that succeeds (for tests of rl.processes)."""
    return value * 2


def job_env(name):
    """A sweep job that reports one variable of its process's environment."""
    import os

    return os.environ.get(name)


def job_raises(message):
    raise ValueError(message)


def job_killed(_):
    import os
    import signal

    os.kill(os.getpid(), signal.SIGKILL)


def job_sleeps(pid_file):
    import os
    import time
    from pathlib import Path

    Path(pid_file).write_text(str(os.getpid()))
    time.sleep(120)
