"""The paper's probabilistic shield baseline: score a grid of controls by forecasting.

When any obstacle has ``phi >= 0``, every control on the grid ``candidates^m`` that lies
in U(x) is scored by forecasting ``horizon`` steps: the robot moves at the velocity the
control produces (held constant), each obstacle at its own constant velocity, and::

    score(u) = sum_{t,i} d_ti - 3 sum_{t,i} max(0, 3 d_min - d_ti)     (-inf if any d_ti < d_min)

The best-scoring control is applied (ties go to the one closest to u_ref). When every
candidate scores -inf, the status is ``"infeasible"``, ``u`` is the candidate whose
closest forecast approach is largest, and ``slack`` is ``d_min`` minus that approach.
Otherwise u_ref is passed through (projected onto U(x) if it lies outside).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ..errors import ConfigurationError, InputTypeError
from ..qp import Constraints, project
from ..result import FilterResult
from .base import Indices, SafetyFilter

PAPER_CANDIDATES = (
    0.0,
    0.001,
    -0.001,
    0.0025,
    -0.0025,
    0.005,
    -0.005,
    0.01,
    -0.01,
    0.02,
    -0.02,
    0.04,
    -0.04,
)


class ProbabilisticShield(SafetyFilter):
    """Sampling shield (``docs/reference-setup.md``, Table III baseline).

    Args:
        index: decides when the shield acts (any phi >= 0): one per-obstacle index or a
            list of them. State indices are refused: the score is the forecast distance
            to the obstacles, which says nothing of a state row (use SSA or CBF for those).
        d_min: the safety distance of the score.
        candidates: values per control axis; the grid is their m-fold product.
        horizon: forecast steps.
        dt: time per forecast step.
    """

    def __init__(
        self,
        index: Indices,
        d_min: float = 0.12,
        candidates: Sequence[float] = PAPER_CANDIDATES,
        horizon: int = 5,
        dt: float = 1.0,
    ) -> None:
        super().__init__(index, decay=0.0)  # no Lie-derivative rows: the score decides
        if self.state_indices or self.obstacle is None:
            names = [i.name for i in self.state_indices]
            raise ConfigurationError(
                f"ProbabilisticShield scores controls by their forecast distance to the "
                f"obstacles, so it takes per-obstacle indices only; got state indices "
                f"{names}. Filter state rows with SSA or CBF."
            )
        if d_min <= 0 or horizon < 1 or dt <= 0 or len(candidates) == 0:
            raise ConfigurationError(
                f"need d_min > 0, horizon >= 1, dt > 0 and candidates; got d_min={d_min}, "
                f"horizon={horizon}, dt={dt}, candidates={candidates!r}."
            )
        self.d_min, self.horizon, self.dt = float(d_min), int(horizon), float(dt)
        m = self.system.n_u
        self.grid = np.array(list(itertools.product(candidates, repeat=m)), dtype=float)
        sys, obs = self.system, self.obstacle
        x, u = sys.state, sys.control
        dim = obs.dim
        x_next = x + self.dt * (sys.f + sys.g @ u)
        v_next = ca.substitute(sys.robot_velocity(dim), x, x_next)
        steps = ca.DM(np.arange(1, self.horizon + 1) * self.dt).T
        robot = sys.robot_position(dim) @ ca.DM.ones(1, self.horizon) + v_next @ steps
        self._robot_forecast = ca.Function("shield_robot", [x, u], [ca.vec(robot)])
        self._steps = np.arange(1, self.horizon + 1) * self.dt

    def filter(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None
    ) -> FilterResult:
        start = time.perf_counter()
        if u_ref is None:
            raise InputTypeError("u_ref is None; pass the reference control, shape (m,).")
        xa, oa, ua = self.check_inputs(x, obstacles, u_ref)
        assert ua is not None
        c, phi, active = self._constraints(xa, oa)
        box = Constraints(
            np.zeros((0, ua.size)), np.zeros(0), c.u_min, c.u_max, c.input_A, c.input_b
        )
        if not np.any(active):
            sol = project(np.eye(ua.size), ua, box)
            return FilterResult(
                sol.u, sol.status, 0.0, phi, active, time.perf_counter() - start, self.rows
            )
        inside = self.grid @ box.hard_A.T <= box.hard_b + 1e-12
        cands = self.grid[np.all(inside, axis=1)]
        if cands.shape[0] == 0:
            raise ConfigurationError(
                f"no candidate control lies in the control set at x={xa.tolist()}; add 0 or "
                "smaller values to candidates."
            )
        dim = self.index.obstacle.dim
        robot = np.asarray(self._robot_forecast(xa, cands.T)).T.reshape(-1, self.horizon, dim)
        pos, vel = (np.asarray(v).T for v in self.index.obstacle.kinematics_fn(oa.T))
        obst = pos[None, :, :] + self._steps[:, None, None] * vel[None, :, :]  # (H, K, dim)
        dist = np.linalg.norm(robot[:, :, None, :] - obst[None], axis=-1)  # (C, H, K)
        penalty = np.maximum(0.0, 3 * self.d_min - dist).sum(axis=(1, 2))
        score = dist.sum(axis=(1, 2)) - 3 * penalty
        closest = dist.min(axis=(1, 2))
        score[closest < self.d_min] = -np.inf
        gap = np.linalg.norm(cands - ua, axis=1)
        if np.isfinite(score.max()):
            best = np.lexsort((gap, -score))[0]
            status, slack = "projected", 0.0
        else:
            best = np.lexsort((gap, -closest))[0]
            status, slack = "infeasible", float(self.d_min - closest[best])
        u = cands[best].copy()
        if status == "projected" and np.array_equal(u, ua):
            status = "passthrough"
        return FilterResult(u, status, slack, phi, active, time.perf_counter() - start, self.rows)  # type: ignore[arg-type]
