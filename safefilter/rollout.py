"""A predictive filter's plan step by step (:meth:`PredictiveFilter.rollout`): the
predicted states, obstacles and controls, and the margins at every step, to see where and
why a plan fails. Evaluated by the same CasADi expressions as the plans themselves."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigurationError

if TYPE_CHECKING:
    from .predictive import PredictiveFilter


@dataclass(frozen=True)
class Rollout:
    """A plan step by step (:meth:`PredictiveFilter.rollout`), under the motion model.

    Attributes:
        backup: the backup that goes on after the first control.
        states: (N + 1, n), the robot's predicted states x_0 .. x_N.
        obstacles: (N + 1, K, n_o), the obstacles' predicted states.
        controls: (N, m), the controls applied: the first, then the backup's.
        margins: (N, K + 1), at x_1 .. x_N: each obstacle's distance beyond
            ``keep_distance`` and the prediction's error growth (1e30 without
            ``keep_distance``), then how well the one-step filter's best witness control
            meets every row it imposes there (>= 0: a safe control exists; at x_N with
            ``terminal="clear"``, also no row constrained). The plan holds where all are
            >= 0.
    """

    backup: str
    states: NDArray[np.float64]
    obstacles: NDArray[np.float64]
    controls: NDArray[np.float64]
    margins: NDArray[np.float64]

    @property
    def margin(self) -> float:
        """The plan's smallest margin (a result's ``margin``)."""
        return float(self.margins.min())

    @property
    def holds(self) -> bool:
        """Whether every margin is >= 0."""
        return self.margin >= 0

    @property
    def first_failure(self) -> int | None:
        """The first step (1 .. N) where some margin is negative; None where it holds."""
        bad = np.flatnonzero(self.margins.min(axis=1) < 0)
        return int(bad[0]) + 1 if bad.size else None


def rollout(
    pf: PredictiveFilter,
    x: ArrayLike,
    obstacles: ArrayLike | None,
    u0: ArrayLike,
    backup: str | int = 0,
) -> Rollout:
    """See :meth:`PredictiveFilter.rollout`."""
    names = [b.name for b in pf.backups]
    if isinstance(backup, str):
        if backup not in names:
            raise ConfigurationError(f"backup {backup!r} is not one of {names}.")
        j = names.index(backup)
    elif isinstance(backup, int) and not isinstance(backup, bool) and 0 <= backup < len(names):
        j = backup
    else:
        raise ConfigurationError(f"backup must be a name in {names} or an index; got {backup!r}.")
    xa, oa, ua = pf.one_step.check_inputs(x, obstacles, u0)
    from .predictive import padded

    k = oa.shape[0]
    o, mask = padded(oa, pf.n_obstacle)
    slots = len(mask)
    if slots not in pf._stages:
        pc = pf._pieces(slots)
        pf._stages[slots] = ca.Function(
            "pf_stage", [pc.x, pc.o, pc.mask, pc.k],
            [pc.fx, pc.gx, pc.o_next, ca.horzcat(*pc.firsts), ca.horzcat(*pc.here),
             ca.horzcat(*pc.end)],
        )  # fmt: skip
    stage = pf._stages[slots]
    states, obs, controls, margins = [xa], [o.copy()], [], []
    u = np.asarray(ua, dtype=float)
    for step in range(1, pf.horizon + 1):
        fx, gx, o_next, *_ = stage(states[-1], obs[-1].T, mask, step - 1)
        controls.append(u)
        states.append(states[-1] + pf.dt * np.asarray(fx + gx @ u).reshape(-1))
        obs.append(np.asarray(o_next).T)
        *_, laws, here, end = stage(states[-1], obs[-1].T, mask, step)
        at = np.asarray(end if step == pf.horizon else here)[:, j]
        margins.append(np.r_[at[:k], at[slots]])
        u = np.asarray(laws)[:, j]
    return Rollout(
        pf.backups[j].name, np.array(states), np.array(obs)[:, :k], np.array(controls),
        np.array(margins),
    )  # fmt: skip
