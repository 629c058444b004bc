"""Safety indices phi(x, o) and their Lie derivatives, derived symbolically once.

For a system ``x_dot = f(x) + g(x) u`` and an obstacle ``o_dot = h(o)``::

    phi_dot = L_f phi + L_g phi u
    L_f phi = d phi/dx f(x) + d phi/do h(o)     (the obstacle's own motion included)
    L_g phi = d phi/dx g(x)
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .errors import ConfigurationError, IndexDefinitionError, RelativeDegreeError
from .systems import ControlAffineSystem, ObstacleModel


class SafetyIndex:
    """A safety index ``phi(x, o)`` with ``L_f phi`` and ``L_g phi`` for one obstacle.

    Args:
        system: the robot.
        obstacle: the obstacle model; ``phi`` may use its state symbols.
        phi: a scalar ``SX`` expression in ``system.state`` and ``obstacle.state``.
        robot_only: differentiate only with respect to the robot state, ignoring the
            obstacle's motion (the paper's reference implementation; for comparison only).

    Raises:
        IndexDefinitionError: phi is not scalar, uses other symbols, or ignores the state.
        RelativeDegreeError: ``L_g phi`` is identically zero.
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        obstacle: ObstacleModel,
        phi: ca.SX,
        *,
        robot_only: bool = False,
        name: str = "phi",
    ) -> None:
        self.system = system
        self.obstacle = obstacle
        self.robot_only = robot_only
        self.name = name
        phi = ca.SX(phi)
        if phi.shape != (1, 1):
            raise IndexDefinitionError(f"phi must be a scalar expression; got shape {phi.shape}.")
        x, o = system.state, obstacle.state
        allowed = {s.name() for s in ca.symvar(ca.vertcat(x, o))}
        extra = sorted({s.name() for s in ca.symvar(phi)} - allowed)
        if extra:
            raise IndexDefinitionError(
                f"phi uses symbols {extra} that are neither the system state nor the obstacle "
                "state; substitute numbers for parameters before building the index."
            )
        if not ca.depends_on(phi, x):
            raise IndexDefinitionError(
                "phi does not depend on the robot state, so no control can change it; "
                "write phi in terms of system.state (e.g. the robot-obstacle distance)."
            )
        dphi_dx = ca.jacobian(phi, x)
        lf = dphi_dx @ system.f
        if not robot_only:
            lf = lf + ca.jacobian(phi, o) @ obstacle.state_dot
        lg = dphi_dx @ system.g
        if all(lg[i].is_zero() for i in range(lg.numel())):
            raise RelativeDegreeError(
                "L_g phi is identically zero: the control does not appear in phi_dot "
                "(relative degree above one), so the filter could never act. Add a "
                "derivative term, e.g. phi = d_min**2 - d**2 - k * d_dot."
            )
        self.phi = phi
        self.lf = lf
        self.lg = lg
        self.function = ca.Function(
            f"{name}_lie", [x, o], [phi, lf, lg.T], ["x", "o"], ["phi", "Lf", "Lg"]
        )
        self._maps: dict[int, ca.Function] = {}
        self._phi_fn = ca.Function(f"{name}_expr", [x, o], [phi], ["x", "o"], ["phi"])
        try:
            sep = system.robot_position(obstacle.dim) - obstacle.position
            self._separation: ca.Function | None = ca.Function(
                "separation", [x, o], [ca.norm_inf(sep)]
            )
        except ConfigurationError:  # no robot position to compare with: messages say less
            self._separation = None

    def __reduce__(self) -> tuple:
        """Pickle by the system, the obstacle model and phi as a serialised CasADi function."""
        return (
            _rebuild_index,
            (self.system, self.obstacle, self._phi_fn, self.robot_only, self.name),
        )

    def undefined_message(
        self,
        x: NDArray[np.float64],
        o: NDArray[np.float64],
        phi: float,
        lf: float,
        lg: NDArray[np.float64],
        which: str,
    ) -> str:
        """Why phi or its derivatives are not finite for obstacle ``o`` at ``x``."""
        with np.errstate(all="ignore"):
            sep = float(self._separation(x, o)) if self._separation is not None else np.nan
        where = f"{which} ({o.tolist()}) at x={x.tolist()}"
        if sep == 0.0:
            return (
                f"phi or its derivatives are not finite for {where}: the obstacle is exactly "
                "at the robot's position (d = 0), where d_dot is undefined. Treat it as a "
                "collision before calling the filter."
            )
        biggest = float(np.max(np.abs(np.concatenate([x, o]))))
        if biggest > 1e100 or np.isinf(sep):
            return (
                f"phi or its derivatives overflow double precision for {where}: the numbers "
                f"are as large as {biggest:.3g} (robot and obstacle {sep:.3g} apart per axis), "
                f"so d**2 and its derivatives exceed 1.8e308 (phi={phi}, L_f phi={lf}). "
                "Rescale the problem (other units) or drop obstacles that far away."
            )
        return (
            f"phi or its derivatives are not finite for {where} (phi={phi}, L_f phi={lf}, "
            f"L_g phi={lg.tolist()}): the index is undefined at this state; check its "
            "expression for a division by zero or a function outside its domain."
        )

    @property
    def n_obstacle(self) -> int:
        """Columns of one row of the obstacle array."""
        return self.obstacle.n_o

    def evaluate(
        self, x: NDArray[np.float64], obstacles: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """phi (K,), L_f phi (K,) and L_g phi (K, m) for obstacles of shape (K, n_o)."""
        k = obstacles.shape[0]
        m = self.system.n_u
        if k == 0:
            return np.zeros(0), np.zeros(0), np.zeros((0, m))
        fn = self._maps.get(k)
        if fn is None:
            fn = self._maps[k] = self.function.map(k)
        phi, lf, lg = fn(x, obstacles.T)
        return (
            np.asarray(phi, dtype=float).reshape(k),
            np.asarray(lf, dtype=float).reshape(k),
            np.asarray(lg, dtype=float).T.reshape(k, m),
        )

    @classmethod
    def distance(
        cls,
        system: ControlAffineSystem,
        obstacle: ObstacleModel,
        d_min: float,
        k: float,
        n: float = 2,
        **kwargs: object,
    ) -> SafetyIndex:
        """The paper's index ``phi = d_min**n - d**n - k * d_dot``.

        ``d`` is the robot-obstacle distance and ``d_dot`` its rate of change, from the
        system's and the obstacle's position and velocity expressions.
        """
        if d_min <= 0 or k < 0 or n <= 0:
            raise ConfigurationError(
                f"distance index needs d_min > 0, k >= 0, n > 0; got d_min={d_min}, k={k}, n={n}."
            )
        dim = obstacle.dim
        rel_p = system.robot_position(dim) - obstacle.position
        rel_v = system.robot_velocity(dim) - obstacle.velocity
        d = ca.norm_2(rel_p)
        d_dot = ca.dot(rel_p, rel_v) / d
        phi = d_min**n - d**n - k * d_dot
        return cls(system, obstacle, phi, **kwargs)  # type: ignore[arg-type]


def _rebuild_index(
    system: ControlAffineSystem,
    obstacle: ObstacleModel,
    phi_fn: ca.Function,
    robot_only: bool,
    name: str,
) -> SafetyIndex:
    phi = phi_fn(system.state, obstacle.state)
    return SafetyIndex(system, obstacle, phi, robot_only=robot_only, name=name)
