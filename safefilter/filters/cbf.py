"""Control barrier function filters: the SSA index as a barrier, and the linear barrier.

With ``h = -phi`` as barrier, the CBF condition ``h_dot >= -gamma h`` is::

    minimize_u  ||u - u_ref||^2
    subject to  L_f phi_i + L_g phi_i u <= -gamma phi_i   for every sensed obstacle i
                u in U(x)

Unlike SSA, every obstacle passed in is constrained, safe ones included.
"""

from __future__ import annotations

import casadi as ca

from ..errors import ConfigurationError
from ..index import SafetyIndex
from ..systems import ControlAffineSystem, ObstacleModel
from .base import SafetyFilter


class CBF(SafetyFilter):
    """A CBF filter on ``h = -phi``: one constraint for every obstacle passed in.

    Args:
        index: the safety index (the paper's "CBF with the SSA index" uses SSA's phi).
        gamma: the class-K gain.
    """

    constrain_all = True

    def __init__(self, index: SafetyIndex, gamma: float = 0.5) -> None:
        if not gamma > 0:
            raise ConfigurationError(f"gamma must be positive; got {gamma}.")
        super().__init__(index, decay=gamma)
        self.gamma = float(gamma)


class LinearCBF(CBF):
    """The paper's linear barrier baseline ``h = p^T (x_r - x_o) + q``.

    ``p`` has entries ``sign(dp_i)`` on the relative position and ``k sign(dp_i)`` on the
    relative velocity (the sign of the relative position held fixed when differentiating),
    ``q = -d_min``; the filter is a :class:`CBF` on ``phi = -h`` with gain ``gamma``.
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        obstacle: ObstacleModel,
        d_min: float = 0.12,
        k: float = 1.0,
        gamma: float = 0.5,
    ) -> None:
        dim = obstacle.dim
        dp = system.robot_position(dim) - obstacle.position
        dv = system.robot_velocity(dim) - obstacle.velocity
        sign = ca.sign(dp)  # its derivative is zero: p is constant along the motion
        h = ca.dot(sign, dp) + k * ca.dot(sign, dv) - d_min
        super().__init__(SafetyIndex(system, obstacle, -h, name="linear_barrier"), gamma)
        self.d_min, self.k = float(d_min), float(k)
