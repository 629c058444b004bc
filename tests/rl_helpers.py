"""Small configurations that train in seconds, for the rl tests."""

from rl.config import RunConfig, TD3Config

TINY_TD3 = TD3Config(hidden=32, batch_size=32, learning_starts=64, buffer_size=20_000)


def tiny(variant: str, seed: int = 0, steps: int = 60) -> RunConfig:
    return RunConfig(
        variant=variant, seed=seed, td3=TINY_TD3, max_episode_steps=steps, rnd_hidden=16, rnd_out=8
    )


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
