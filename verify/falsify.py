"""A quick search for states where a filter has no safe control, before a proof.

Random states in the box (those meeting ``where``) are scored by the filter's own exact
phase one, ``t* = min_{u in U(x)} max_i (L_f phi_i + L_g phi_i u + eta phi_i)`` for one
obstacle (or ``obstacles`` at once, their states stacked in ``o``); the worst ones are
then improved by a shrinking random local search. A positive result is a real
counterexample; a non-positive one proves nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safefilter import EmptyControlSetError, SafetyFilter, UndefinedIndexError
from safefilter.qp import min_violation

from .bounds import obstacle_state
from .certify import read_region


@dataclass(frozen=True)
class Falsification:
    """The worst state found: ``slack`` > 0 means no safe control exists there."""

    x: NDArray[np.float64]
    o: NDArray[np.float64]
    slack: float
    evaluated: int

    @property
    def found(self) -> bool:
        """True when a counterexample was found."""
        return self.slack > 1e-12


def violation(filt: SafetyFilter, x: NDArray[np.float64], o: NDArray[np.float64]) -> float:
    """The filter's phase-one optimum at (x, o); -inf where no constraint is active. ``o``
    is one obstacle's state or several stacked (the filter's obstacle rows, flattened)."""
    try:
        rows = o.reshape(-1, filt.n_obstacle) if filt.n_obstacle else o[None, :]
        c, _, active = filt.constraints(x, rows)
    except UndefinedIndexError:
        return -np.inf
    if not active.any():
        return -np.inf
    try:
        return min_violation(c)[0]
    except EmptyControlSetError:
        return np.inf


def falsify(
    filt: SafetyFilter,
    x_box: tuple[ArrayLike, ArrayLike],
    o_box: tuple[ArrayLike, ArrayLike] | None,
    *,
    where: Sequence[ca.SX] = (),
    samples: int = 2000,
    refine: int = 200,
    seed: int | np.random.Generator = 0,
    obstacles: int = 1,
) -> Falsification:
    """Search the box for the state of largest phase-one violation (see module docstring).
    ``o_box`` is None for a filter of state indices only (no obstacle); with
    ``obstacles`` = K each of K obstacles is anywhere in it and meets ``where``, and the
    result's ``o`` stacks their states."""
    if not isinstance(filt, SafetyFilter):
        raise TypeError(
            f"falsify needs a safety filter (SSA(index, eta), CBF(index, gamma), ...); got "
            f"{type(filt).__name__}."
        )
    for name, value, least in (
        ("samples", samples, 1),
        ("refine", refine, 0),
        ("obstacles", obstacles, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an integer >= {least}; got {value!r}.")
    rng = np.random.default_rng(seed)
    idx = filt.index
    if o_box is None:
        if idx.per_obstacle:
            raise ValueError(
                "o_box is None, but the filter's per-obstacle index needs the obstacle's bounds."
            )
        o_box = (np.zeros(0), np.zeros(0))
    n_x, n_o = idx.system.n_x, obstacle_state(idx).numel()
    count = obstacles if idx.per_obstacle else 1
    lo, hi = read_region(x_box, o_box, n_x, n_o, count)
    cond = ca.Function(
        "where",
        [idx.system.state, obstacle_state(idx)],
        [ca.vertcat(*[ca.SX(w) for w in where]) if where else ca.SX(1, 1)],
    )

    def score(z: NDArray[np.float64]) -> float:
        each = z[n_x:].reshape(count, n_o)
        if where and any(np.any(np.asarray(cond(z[:n_x], o)) < 0) for o in each):
            return -np.inf
        return violation(filt, z[:n_x], z[n_x:])

    zs = lo + (hi - lo) * rng.uniform(size=(samples, lo.size))
    scores = np.array([score(z) for z in zs])
    best = int(np.argmax(scores))
    z, s = zs[best], scores[best]
    step = 0.1 * (hi - lo)
    for _ in range(refine):
        cand = np.clip(z + step * rng.normal(size=lo.size), lo, hi)
        sc = score(cand)
        if sc > s:
            z, s = cand, sc
        else:
            step *= 0.97
    return Falsification(z[:n_x].copy(), z[n_x:].copy(), float(s), samples + refine)
