"""The paper's learning variants as data, and the filter and environment each one trains in.

Every variant is one configuration of the same training loop (:mod:`rl.runner`):

| variant | filter | exploration | learning from the filter |
| --- | --- | --- | --- |
| RL | none | Gaussian action noise | - |
| PSN+RL | none | parameter space noise | - |
| RND+RL | none | Gaussian + RND intrinsic reward | - |
| SSA+RL | SSA | Gaussian | - |
| Adapted SSA+RL | adapted SSA | Gaussian | - |
| PSN+SSA+RL | SSA | parameter space noise | - |
| RND+SSA+RL | SSA | Gaussian + RND intrinsic reward | - |
| LfD+SSA+RL | SSA | Gaussian | filter's actions in a demonstration buffer |
| Penalty+SSA+RL | SSA | Gaussian | reward minus ``||a_ssa - a||^2`` |

Table III's filter baselines (:data:`BASELINES`) are the same loop behind another filter:
Probabilistic Shields+RL (the sampling shield), CBF+RL (the linear barrier) and CBF+Safety
Index phi+RL (SSA's phi, every sensed obstacle constrained).

The filter is part of the environment (``envs.SafetyFilterWrapper``), compiled to C when a
compiler is there; the learner acts in the policy's range (+-0.005), the filter may use
the environment's (+-0.04).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

import envs
from safefilter import (
    CBF,
    SSA,
    AdaptedSSA,
    CodegenError,
    ControlAffineSystem,
    LinearCBF,
    ObstacleModel,
    PredictiveFilter,
    ProbabilisticShield,
    SafetyIndex,
)


@dataclass(frozen=True)
class Variant:
    """One learning variant: which filter and which of the paper's techniques."""

    name: str
    filter: str | None = None
    """None (plain RL) or a key of :data:`FILTERS`."""
    psn: bool = False
    """Parameter space noise instead of Gaussian action noise."""
    rnd: bool = False
    """Add RND's intrinsic reward to the learner's reward."""
    lfd: bool = False
    """Store safety-intervened transitions, with the filter's action, in a demonstration
    buffer that supplies part of every batch (only there, by default: see
    :attr:`rl.config.RunConfig.lfd_buffers`)."""
    penalty: bool = False
    """Subtract ``||a_filter - a||^2`` from the learner's reward."""
    algo: str = "td3"
    """The learner: "td3" (every variant of Tables I and II) or "cpo"."""
    sensing_range: float | None = None
    """The environment's sensing range where it is not the paper's 0.18: the predictive
    filter predicts the obstacles over its horizon, so it needs to see farther."""


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("RL"),
        Variant("PSN+RL", psn=True),
        Variant("RND+RL", rnd=True),
        Variant("SSA+RL", "ssa"),
        Variant("Adapted SSA+RL", "adapted_ssa"),
        Variant("PSN+SSA+RL", "ssa", psn=True),
        Variant("RND+SSA+RL", "ssa", rnd=True),
        Variant("LfD+SSA+RL", "ssa", lfd=True),
        Variant("Penalty+SSA+RL", "ssa", penalty=True),
    )
}
"""Table I's nine variants, in the paper's order."""

BASELINES: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("Probabilistic Shields+RL", "shield"),
        Variant("CBF+RL", "linear_cbf"),
        Variant("CBF+Safety Index phi+RL", "cbf"),
        Variant("CPO", algo="cpo"),
    )
}
"""Table III's baselines: three filters behind the same TD3 loop, and CPO (no filter; the
collision is its cost)."""

CPO_MAIN = "CPO (omnisafe)"
"""Table III's main CPO row: CPO with the reference library's constants
(``--cpo-preset omnisafe``); "CPO", with this project's, is its second."""

PREDICTIVE_RANGE = 0.3
"""The predictive variants' sensing range: the obstacles that can reach the robot within
the predictive filter's 10-step horizon at the speeds of the field."""

PREDICTIVE: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("Predictive SSA+RL", "predictive_ssa", sensing_range=PREDICTIVE_RANGE),
        Variant(
            "LfD+Predictive SSA+RL", "predictive_ssa", lfd=True, sensing_range=PREDICTIVE_RANGE
        ),
        Variant("SSA+RL (range 0.3)", "ssa", sensing_range=PREDICTIVE_RANGE),
    )
}
"""The look-ahead filter (:class:`safefilter.PredictiveFilter` around SSA) behind the same
TD3 loop, and SSA+RL sensing as far (so that a gain shown is the look-ahead's)."""

ALL_VARIANTS: dict[str, Variant] = {**VARIANTS, **BASELINES, **PREDICTIVE}

FILTERS = ("ssa", "adapted_ssa", "cbf", "linear_cbf", "shield", "predictive_ssa")


def variant(name: str) -> Variant:
    """The variant called ``name`` (the paper's spelling; case and spaces are ignored)."""
    key = {_slug(k): k for k in ALL_VARIANTS}.get(_slug(name))
    if key is None:
        raise ValueError(f"unknown variant {name!r}; choose one of {list(ALL_VARIANTS)}.")
    return ALL_VARIANTS[key]


def _slug(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


def slug(name: str) -> str:
    """A file-name form of a variant name: "Adapted SSA+RL" -> "adapted-ssa-rl"."""
    out = "".join(ch if ch.isalnum() else "-" for ch in name.lower())
    return "-".join(part for part in out.split("-") if part)


def robot_system(model: str) -> ControlAffineSystem:
    """The filter's robot: "one_step" (the authors' x_dot = (v + u, u)) or "continuous"."""
    if model not in ("one_step", "continuous"):
        raise ValueError(f"robot_model must be 'one_step' or 'continuous'; got {model!r}.")
    return ControlAffineSystem.double_integrator(
        2, u_max=0.04, v_max=0.02, one_step=model == "one_step"
    )


def make_filter(kind: str, model: str = "one_step", slots: int = 8, k: float = 1.0) -> Any:
    """The paper's filter of ``kind`` (see :data:`FILTERS`), compiled where possible, on
    the distance index with gain ``k`` (the linear barrier keeps the paper's k = 1)."""
    system = robot_system(model)
    obstacle = ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=k)
    builders: dict[str, Callable[[], Any]] = {
        "ssa": lambda: SSA(index, eta=0.5),
        "adapted_ssa": lambda: AdaptedSSA(index, eta=0.5, horizon=3),
        "cbf": lambda: CBF(index, gamma=0.5),
        "linear_cbf": lambda: LinearCBF(system, obstacle, d_min=0.12, k=1.0, gamma=0.5),
        "shield": lambda: ProbabilisticShield(index, d_min=0.12),
        "predictive_ssa": lambda: predictive_ssa(index),
    }
    if kind not in builders:
        raise ValueError(f"unknown filter {kind!r}; choose one of {list(builders)}.")
    filt = builders[kind]()
    if kind == "shield":
        return filt
    try:
        return filt.compile(max_obstacles=slots)
    except CodegenError:  # no compiler or no usable cache: the same filter, in NumPy
        return filt


def predictive_ssa(index: SafetyIndex) -> PredictiveFilter:
    """The paper's SSA looking 10 steps ahead: plans keep 0.03 (the collision distance)
    from every obstacle, beyond the constant-velocity prediction's error for the field's
    largest acceleration (2 * 2e-5 per axis and step)."""
    return PredictiveFilter(
        SSA(index, eta=0.5), horizon=10, keep_distance=0.03,
        obstacle_acceleration=4e-5 * 2**0.5,
    )  # fmt: skip


def make_env(
    v: Variant, model: str = "one_step", slots: int = 8, max_steps: int = 1000, k: float = 1.0
) -> gym.Env:
    """The clustered dynamic environment, behind the variant's filter if it has one."""
    extra: dict[str, Any] = {} if v.sensing_range is None else {"sensing_range": v.sensing_range}
    env = gym.make("ClusteredDynamic-v0", max_episode_steps=max_steps, **extra)
    if v.filter is None:
        return env
    return envs.SafetyFilterWrapper(env, make_filter(v.filter, model, slots, k))
