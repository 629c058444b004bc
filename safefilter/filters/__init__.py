"""Safety filters: one file per family, one call for all."""

from .base import SafetyFilter
from .cbf import CBF, LinearCBF, linear_barrier
from .shield import ProbabilisticShield
from .ssa import SSA, AdaptedSSA

__all__ = [
    "SSA",
    "AdaptedSSA",
    "CBF",
    "LinearCBF",
    "ProbabilisticShield",
    "SafetyFilter",
    "linear_barrier",
]
