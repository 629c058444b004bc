"""Shared fixtures: the paper's system, obstacle and index, and a unicycle index; and the
filter's exact LP as the judge of a state index's certificate."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import verify.strategies  # noqa: F401  (registers and loads the hypothesis profiles)

try:  # the rl tests' networks are small: one thread is faster than two fighting
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - torch is in the dev install
    pass
from safefilter import SSA, ControlAffineSystem, ObstacleModel, SafetyIndex
from verify.falsify import violation


@pytest.fixture(scope="session")
def paper_system() -> ControlAffineSystem:
    return ControlAffineSystem.double_integrator(dim=2, u_max=0.04, v_max=0.02)


@pytest.fixture(scope="session")
def obstacle() -> ObstacleModel:
    return ObstacleModel.constant_velocity(dim=2)


@pytest.fixture(scope="session")
def paper_index(paper_system, obstacle) -> SafetyIndex:
    return SafetyIndex.distance(paper_system, obstacle, d_min=0.12, k=1.0)


@pytest.fixture(scope="session")
def unicycle_index(obstacle) -> SafetyIndex:
    system = ControlAffineSystem.unicycle(a_max=1.0, omega_max=2.0)
    x, o = system.state, obstacle.state
    rel = x[:2] - o[:2]
    d = ca.norm_2(rel)
    heading = ca.vertcat(ca.cos(x[2]), ca.sin(x[2]))
    d_dot = ca.dot(rel, x[3] * heading - o[2:]) / d
    return SafetyIndex(system, obstacle, 0.3**2 - d**2 - 0.5 * d_dot)


def random_scene(rng: np.random.Generator, k: int, spread: float = 0.15):
    """A robot state inside the paper's velocity bounds and k nearby moving obstacles."""
    x = np.concatenate([rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.02, 0.02, 2)])
    obs = np.column_stack(
        [
            x[0] + rng.uniform(-spread, spread, k),
            x[1] + rng.uniform(-spread, spread, k),
            rng.uniform(-0.02, 0.02, (k, 2)),
        ]
    )
    return x, obs


def lp_violation(index, eta, x, o=None):
    """The filter's exact LP at (x, o): min over U(x) of the safety row's violation
    (verify.falsify's measure; -inf where no row is active, inf where U(x) is empty). A
    state index has no obstacle (o None)."""
    return violation(SSA(index, max(eta, 1e-12)), x, np.zeros(0) if o is None else o)


def sampled_ok(index, eta, box, n=300, seed=0):
    """The claim at n random states of the box and its corners, by the filter's LP."""
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(b, float) for b in box)
    points = [lo, hi, *rng.uniform(lo, hi, (n, lo.size))]
    return max(lp_violation(index, eta, p) for p in points) <= 1e-9
