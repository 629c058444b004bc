"""rl: TD3, the paper's learning variants, and a resumable experiment runner.

- :mod:`rl.td3` TD3; :mod:`rl.buffers` replay buffers; :mod:`rl.exploration` PSN, RND.
- :mod:`rl.variants` the nine variants as data, and their filters and environments.
- :mod:`rl.runner` one run (variant, seed), written per episode and resumable.
- :mod:`rl.experiments` the command line: sweeps, tables, plots; :mod:`rl.tables`.
"""

try:
    import torch  # noqa: F401
except ImportError as exc:  # the base install has no PyTorch
    raise ImportError(
        "rl needs PyTorch and the plotting and statistics packages of the '[all]' extra: "
        "pip install 'safefilter-toolkit[all]' (or -e '.[all]' in a checkout)."
    ) from exc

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
