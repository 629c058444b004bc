"""Control barrier function filters: the SSA index as a barrier, and the linear barrier.

With ``h = -phi`` as barrier, the CBF condition ``h_dot >= -gamma h`` is::

    minimize_u  ||u - u_ref||^2
    subject to  L_f phi_i + L_g phi_i u <= -gamma phi_i   for every row i
                u in U(x)

Unlike SSA, every row is constrained, safe ones included: every obstacle passed in, for
a per-obstacle index, and every row of a state index. A lifted row (relative degree two,
``phi + k phi_dot``) is the high-order barrier ``psi = phi_dot + phi / k`` times ``k``, so
its row is the high-order CBF condition ``psi_dot <= -gamma psi``.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca

from ..clf import CLF, QuadraticCost
from ..index import SafetyIndex
from ..systems import ControlAffineSystem, ObstacleModel
from .base import Index, Indices, SafetyFilter, gains, index_list


class CBF(SafetyFilter):
    """A CBF filter on ``h = -phi``: one constraint for every row.

    Args:
        index: the safety index (the paper's "CBF with the SSA index" uses SSA's phi), or
            a list of indices, per-obstacle and state ones mixed.
        gamma: the class-K gain; one number for every index, or one per index.
        clf: control Lyapunov functions to track besides (:class:`~safefilter.CLF`, one or
            a list): the CLF-CBF QP, the barriers hard and the CLFs relaxed.
        cost: a :class:`~safefilter.QuadraticCost` objective in place of ``|u - u_ref|^2``
            (the call then takes ``u_ref=None``).
    """

    constrain_all = True

    def __init__(
        self,
        index: Indices,
        gamma: float | Sequence[float] = 0.5,
        clf: CLF | Sequence[CLF] | None = None,
        cost: QuadraticCost | None = None,
    ) -> None:
        self.gammas = gains(gamma, len(index_list(index, type(self).__name__)), "gamma")
        super().__init__(index, decay=self.gammas, clf=clf, cost=cost)
        self.gamma = self.decay
        """gamma when every index has the same one (else None: see ``gammas``)."""


class LinearCBF(CBF):
    """The paper's linear barrier baseline ``h = p^T (x_r - x_o) + q``.

    ``p`` has entries ``sign(dp_i)`` on the relative position and ``k sign(dp_i)`` on the
    relative velocity (the sign of the relative position held fixed when differentiating),
    ``q = -d_min``; the filter is a :class:`CBF` on ``phi = -h`` with gain ``gamma``.
    Further indices (``also``: state indices, say) are constrained beside it, with the
    same gain or one each (``gamma`` then has one entry per index, the barrier's first).
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        obstacle: ObstacleModel,
        d_min: float = 0.12,
        k: float = 1.0,
        gamma: float | Sequence[float] = 0.5,
        also: Index | Sequence[Index] = (),
        clf: CLF | Sequence[CLF] | None = None,
        cost: QuadraticCost | None = None,
    ) -> None:
        barrier = linear_barrier(system, obstacle, d_min, k)
        extra = [also] if hasattr(also, "per_obstacle") else list(also)  # type: ignore[arg-type]
        super().__init__([barrier, *extra], gamma, clf=clf, cost=cost)
        self.d_min, self.k = float(d_min), float(k)


def linear_barrier(
    system: ControlAffineSystem, obstacle: ObstacleModel, d_min: float = 0.12, k: float = 1.0
) -> SafetyIndex:
    """The paper's linear barrier as a per-obstacle index ``phi = -h`` (see :class:`LinearCBF`)."""
    dim = obstacle.dim
    dp = system.robot_position(dim) - obstacle.position
    dv = system.robot_velocity(dim) - obstacle.velocity
    sign = ca.sign(dp)  # its derivative is zero: p is constant along the motion
    h = ca.dot(sign, dp) + k * ca.dot(sign, dv) - d_min
    return SafetyIndex(system, obstacle, -h, name="linear_barrier")
