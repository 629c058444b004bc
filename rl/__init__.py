"""rl: TD3, the paper's learning variants, and a resumable experiment runner.

- :mod:`rl.td3` TD3; :mod:`rl.buffers` replay buffers; :mod:`rl.exploration` PSN, RND.
- :mod:`rl.variants` the nine variants as data, and their filters and environments.
- :mod:`rl.runner` one run (variant, seed), written per episode and resumable.
- :mod:`rl.experiments` the command line: sweeps, tables, plots; :mod:`rl.tables`.
"""

from .config import RunConfig, StopRule, TD3Config
from .runner import RunPaths, Trainer, run
from .td3 import TD3
from .variants import VARIANTS, Variant

__all__ = [
    "RunConfig",
    "RunPaths",
    "StopRule",
    "TD3",
    "TD3Config",
    "Trainer",
    "VARIANTS",
    "Variant",
    "run",
]
