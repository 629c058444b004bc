"""The one result type every filter returns."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

Status = Literal["passthrough", "projected", "infeasible"]


@dataclass(frozen=True)
class FilterResult:
    """What a filter call decided. Arrays are read-only.

    Attributes:
        u: the control to apply, shape (m,); always finite and inside the control set
            ``U(x)`` (box and state-dependent input constraints).
        status: ``"passthrough"`` (u_ref already met every constraint, ``u == u_ref``),
            ``"projected"`` (u differs from u_ref and meets every constraint) or
            ``"infeasible"`` (no control in U(x) meets all safety constraints; ``u`` is
            the least-violating one, closest to u_ref among those).
        slack: 0 unless infeasible; then the smallest achievable worst violation,
            ``min_{u in U} max_i (L_f phi_i + L_g phi_i u + eta phi_i)`` (in units of phi_dot),
            or the filter's own measure where its docstring says so.
        phi: phi of every obstacle passed in, shape (K,).
        active: which obstacles were constrained, shape (K,) bool.
        solve_time: wall-clock seconds spent in the call.
    """

    u: NDArray[np.float64]
    status: Status
    slack: float
    phi: NDArray[np.float64]
    active: NDArray[np.bool_]
    solve_time: float

    def __post_init__(self) -> None:
        for arr in (self.u, self.phi, self.active):
            arr.setflags(write=False)

    @classmethod
    def _from_fresh(
        cls,
        u: NDArray[np.float64],
        status: Status,
        slack: float,
        phi: NDArray[np.float64],
        active: NDArray[np.bool_],
        solve_time: float,
    ) -> FilterResult:
        """The compiled filter's hot path: fields set directly, arrays made read-only.

        The arrays must be fresh (owned by nobody else); no other checks are made.
        """
        u.setflags(write=False)
        phi.setflags(write=False)
        active.setflags(write=False)
        obj = cls.__new__(cls)
        obj.__dict__.update(
            u=u, status=status, slack=slack, phi=phi, active=active, solve_time=solve_time
        )
        return obj

    @property
    def intervened(self) -> bool:
        """True when the filter changed the reference control (for any reason)."""
        return self.status != "passthrough"

    @property
    def safety_intervened(self) -> bool:
        """True when the filter changed u_ref while some obstacle was constrained.

        A u_ref that only leaves the control set (the robot at its speed limit pushing
        on, no obstacle near) comes back ``"projected"`` onto U(x), but that is the
        control set, not safety: ``intervened`` is True and this is False. This is what
        the paper's authors count (their filter acts only when some phi > 0), and what
        ``envs.SafetyFilterWrapper`` counts as an intervention.
        """
        return self.status != "passthrough" and bool(self.active.any())
