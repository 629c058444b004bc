"""The safe set algorithm and the paper's adapted variant.

SSA solves, at each state::

    minimize_u  ||u - u_ref||^2_Q
    subject to  L_f phi_i + L_g phi_i u <= -eta phi_i   for every row i with phi_i >= 0
                u in U(x)

with Q = I (vanilla) or the adapted metric below. A row is one obstacle of a per-obstacle
index or one row of a state index; ``eta`` may differ per index.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from ..clf import CLF, QuadraticCost
from ..errors import ConfigurationError
from .base import Indices, SafetyFilter, gains, index_list


class SSA(SafetyFilter):
    """The safe set algorithm: constrain the rows whose phi is nonnegative.

    Args:
        index: the safety index, or a list of indices (per-obstacle and state ones mixed).
        eta: the decay rate in ``phi_dot <= -eta phi`` (the paper's 0.5); one number for
            every index, or one per index.
        clf: control Lyapunov functions to track besides, as for :class:`~safefilter.CBF`.
        cost: an objective in place of ``|u - u_ref|^2``, as for :class:`~safefilter.CBF`.
    """

    def __init__(
        self,
        index: Indices,
        eta: float | Sequence[float] = 0.5,
        clf: CLF | Sequence[CLF] | None = None,
        cost: QuadraticCost | None = None,
    ) -> None:
        self.etas = gains(eta, len(index_list(index, type(self).__name__)), "eta")
        super().__init__(index, decay=self.etas, clf=clf, cost=cost)
        self.eta = self.decay
        """eta when every index has the same one (else None: see ``etas``)."""


class AdaptedSSA(SSA):
    """SSA whose projection prefers the direction that stays clear of the obstacles.

    The obstacles passed in (the sensed ones) are forecast at constant velocity for steps
    ``0 .. horizon-1`` relative to the robot, giving points p_j. With
    ``J(theta) = sum_j (-sin(theta) p_jx + cos(theta) p_jy)^2`` (the squared distances to
    the line through the robot with direction theta), ``x1`` is the direction maximising
    J (the clear direction) and ``x2`` its perpendicular, and::

        Q = [x1 x2] diag(J(theta_min), J(theta_max)) [x1 x2]^T

    so a correction along x1 is the cheap one (``docs/reference-setup.md``; the paper's
    printed formula swaps the eigenvalues). This Q equals the scatter matrix
    ``sum_j p_j p_j^T``, which is how it is computed here, in any dimension. It is divided
    by its largest eigenvalue and its eigenvalues are floored at ``min_eigenvalue`` so it
    stays positive definite; with no obstacles Q = I.

    Args:
        index: the safety index, or a list of indices with at least one per-obstacle index
            (the metric comes from its obstacles); the control must act on the position
            directly (as many controls as position dimensions).
        eta: decay rate.
        horizon: forecast steps (the paper's 3).
        dt: time between forecast steps (the paper's 1).
        min_eigenvalue: floor of Q's eigenvalues after normalisation.
    """

    def __init__(
        self,
        index: Indices,
        eta: float | Sequence[float] = 0.5,
        horizon: int = 3,
        dt: float = 1.0,
        min_eigenvalue: float = 1e-3,
    ) -> None:
        super().__init__(index, eta)
        first = self.obstacle_indices[0] if self.obstacle_indices else None
        # its metric is its own: no cost, and a CLF's relaxation would need a metric beside it
        if self.obstacle is None:
            raise ConfigurationError(
                "AdaptedSSA weighs controls by the obstacles' forecast positions, but none of "
                "its indices is per-obstacle; use SSA for state indices alone."
            )
        assert first is not None
        dim = self.obstacle.dim
        if self.system.n_u != dim:
            raise ConfigurationError(
                f"AdaptedSSA weighs controls by position directions, so it needs as many "
                f"controls ({self.system.n_u}) as position dimensions ({dim}); use SSA."
            )
        if horizon < 1 or dt <= 0 or not 0 < min_eigenvalue <= 1:
            raise ConfigurationError(
                f"need horizon >= 1, dt > 0, 0 < min_eigenvalue <= 1; got horizon={horizon}, "
                f"dt={dt}, min_eigenvalue={min_eigenvalue}."
            )
        self.horizon, self.dt, self.min_eigenvalue = int(horizon), float(dt), float(min_eigenvalue)
        x, o = self.system.state, first.obstacle.state
        rel = first.obstacle.position - self.system.robot_position(dim)
        steps = [rel + j * self.dt * first.obstacle.velocity for j in range(self.horizon)]
        points = ca.horzcat(*steps)
        self._scatter = ca.Function(
            "adapted_ssa_scatter", [x, o], [points @ points.T], ["x", "o"], ["S"]
        )

    def metric(self, x: NDArray[np.float64], obstacles: NDArray[np.float64]) -> NDArray[np.float64]:
        """The adapted metric Q at this state (see the class docstring)."""
        m = self.system.n_u
        if obstacles.shape[0] == 0:
            return np.eye(m)
        k = obstacles.shape[0]
        s = np.asarray(self._scatter(x, obstacles.T)).reshape(m, k, m).sum(axis=1)
        w, v = np.linalg.eigh(s)
        if w[-1] <= 0.0:
            return np.eye(m)
        w = np.maximum(w / w[-1], self.min_eigenvalue)
        return (v * w) @ v.T
