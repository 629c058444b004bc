"""Safety indices phi(x, o) and their Lie derivatives, derived symbolically once.

For a system ``x_dot = f(x) + g(x) u`` and an obstacle ``o_dot = h(o)``::

    phi_dot = L_f phi + L_g phi u
    L_f phi = d phi/dx f(x) + d phi/do h(o)     (the obstacle's own motion included)
    L_g phi = d phi/dx g(x)

A row of relative degree two (``L_g phi`` identically zero, the control reaching only
``phi_ddot``) is lifted where the user asks, ``phi + k phi_dot`` (SSA's own construction;
for a CBF it is the high-order barrier ``psi = phi_dot + phi / k``, since
``psi_dot <= -gamma psi`` and ``(phi + k phi_dot)_dot <= -gamma (phi + k phi_dot)`` are
the same row times k). :class:`SafetyIndex` is one row per sensed obstacle;
:class:`~safefilter.state_index.StateIndex` is rows in the robot state alone.
"""

from __future__ import annotations

import re
from typing import Any, TypeGuard

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .errors import ConfigurationError, IndexDefinitionError, RelativeDegreeError
from .systems import ControlAffineSystem, ObstacleModel


def function_name(name: str, suffix: str) -> str:
    """A valid CasADi function name from an index's (free-form) name."""
    stem = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", str(name))).strip("_")
    if not stem or not stem[0].isalpha():
        stem = "index_" + stem
    return re.sub(r"_+", "_", f"{stem}_{suffix}")


def phi_or_h(phi: Any, h: Any, what: str) -> Any:
    """The index as this toolkit writes it (phi <= 0 safe) from ``phi`` or from ``h`` (h >= 0
    safe, as cbfpy and most barrier texts write it: phi = -h); exactly one of them."""
    if (phi is None) == (h is None):
        raise IndexDefinitionError(
            f"{what}: give phi (phi <= 0 is safe) or h (h >= 0 is safe, the barrier "
            "convention: phi = -h), exactly one of them."
        )
    if h is None:
        return phi
    if isinstance(h, (list, tuple)):  # a state index's rows: one column, each negated
        return -ca.vertcat(*(ca.SX(r) for r in h))
    return -ca.SX(h)


def is_real_number(value: object) -> TypeGuard[float | np.integer | np.floating]:
    """A Python or NumPy int or float, not a bool (True is no gain)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


def check_lifts(lift: object, rows: int, what: str) -> list[float | None]:
    """One lift gain (or None) per row: a number for every row, or one per row."""
    if lift is None or is_real_number(lift):
        lifts = [lift] * rows
    else:
        try:
            lifts = list(lift)  # type: ignore[call-overload]
        except TypeError:
            raise ConfigurationError(
                f"{what}: lift must be a positive number, None, or one of those per row; got "
                f"{lift!r}."
            ) from None
        if len(lifts) != rows:
            raise ConfigurationError(
                f"{what}: lift has {len(lifts)} entries for {rows} rows; give one per row "
                "(None for a row of relative degree one) or a single number."
            )
    out: list[float | None] = []
    for i, k in enumerate(lifts):
        if k is None:
            out.append(None)
            continue
        if not is_real_number(k) or not (np.isfinite(k) and k > 0):
            raise ConfigurationError(
                f"{what}: the lift of row {i} must be a finite positive number (the k in "
                f"phi + k phi_dot); got {k!r}."
            )
        out.append(float(k))
    return out


def lie_rows(
    phi: ca.SX,
    system: ControlAffineSystem,
    lifts: list[float | None],
    what: str,
    obstacle_state: ca.SX | None = None,
    obstacle_dot: ca.SX | None = None,
    hint: str = "",
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """``(phi, L_f phi, L_g phi)`` of the rows of ``phi`` (R x 1), each lifted where its
    lift is a number; L_g is R x m.

    Raises:
        RelativeDegreeError: a row with ``L_g phi = 0`` and no lift (relative degree two or
            more), a lift on a row of relative degree one, or a lifted row whose
            ``L_g`` is still zero (relative degree above two).
    """
    x = system.state

    def lf_of(e: ca.SX) -> ca.SX:
        out = ca.jacobian(e, x) @ system.f
        if obstacle_state is not None and obstacle_dot is not None:
            out = out + ca.jacobian(e, obstacle_state) @ obstacle_dot
        return out

    def zero(row: ca.SX) -> bool:
        return all(row[j].is_zero() for j in range(row.numel()))

    phis, lfs, lgs = [], [], []
    for i, k in enumerate(lifts):
        row = phi[i]
        lg = ca.jacobian(row, x) @ system.g
        where = f"{what} row {i}" if len(lifts) > 1 else what
        if zero(lg) and k is None and zero(ca.jacobian(lf_of(row), x) @ system.g):
            raise RelativeDegreeError(
                f"L_g phi of {where} is identically zero, and so is the control's term in "
                "phi_ddot (relative degree above two): the filter could never act, and "
                "lift=k (phi + k phi_dot) cannot help either. Write the index in terms of a "
                "higher derivative of the state (e.g. include the velocity in phi) so that "
                f"phi_dot or phi_ddot reaches the control{hint}."
            )
        if zero(lg) and k is None:
            raise RelativeDegreeError(
                f"L_g phi of {where} is identically zero: the control does not appear in "
                "phi_dot (relative degree above one), so the filter could never act. Pass "
                "lift=k to constrain phi + k phi_dot instead (relative degree two: a "
                f"position limit under acceleration control, say){hint}."
            )
        if k is not None:
            if not zero(lg):
                raise RelativeDegreeError(
                    f"{where} has relative degree one (the control appears in phi_dot), so "
                    f"lift={k} is not needed and would change the constraint; drop the lift "
                    "for this row (None in a per-row list)."
                )
            row = row + k * lf_of(row)
            lg = ca.jacobian(row, x) @ system.g
            if zero(lg):
                raise RelativeDegreeError(
                    f"{where} has relative degree above two: the control appears neither in "
                    "phi_dot nor in phi_ddot, and only one lift is supported. Write the "
                    "index in terms of a higher derivative of the state (e.g. include the "
                    "velocity in phi) so that phi_dot or phi_ddot reaches the control."
                )
        phis.append(row)
        lfs.append(lf_of(row))
        lgs.append(lg)
    return ca.vertcat(*phis), ca.vertcat(*lfs), ca.vertcat(*lgs)


class SafetyIndex:
    """A safety index ``phi(x, o)`` with ``L_f phi`` and ``L_g phi`` for one obstacle.

    Args:
        system: the robot.
        obstacle: the obstacle model; ``phi`` may use its state symbols.
        phi: a scalar ``SX`` expression in ``system.state`` and ``obstacle.state``.
        robot_only: differentiate only with respect to the robot state, ignoring the
            obstacle's motion (the paper's reference implementation; for comparison only).
        name: names the index in messages and in ``FilterResult.active_rows``.
        lift: for a phi of relative degree two, constrain ``phi + lift * phi_dot``
            (see the module docstring); ``phi`` and its derivatives are then the lifted
            row's.

    Raises:
        IndexDefinitionError: phi is not scalar, uses other symbols, or ignores the state.
        RelativeDegreeError: ``L_g phi`` is identically zero and no lift was given, a lift
            was given for a phi of relative degree one, or the relative degree is above two.
    """

    per_obstacle = True
    """One constraint row per sensed obstacle (a state index has fixed rows)."""

    def __init__(
        self,
        system: ControlAffineSystem,
        obstacle: ObstacleModel,
        phi: ca.SX | None = None,
        *,
        h: ca.SX | None = None,
        robot_only: bool = False,
        name: str = "phi",
        lift: float | None = None,
    ) -> None:
        self.system = system
        self.obstacle = obstacle
        self.robot_only = robot_only
        self.name = name
        (self.lift,) = check_lifts(lift, 1, f"index {name!r}")
        phi = ca.SX(phi_or_h(phi, h, f"index {name!r}"))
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
        self.base_phi = phi
        phi, lf, lg = lie_rows(
            phi,
            system,
            [self.lift],
            f"index {name!r}",
            None if robot_only else o,
            None if robot_only else obstacle.state_dot,
            hint=", or add a derivative term, e.g. phi = d_min**2 - d**2 - k * d_dot",
        )
        self.phi = phi
        self.lf = lf
        self.lg = lg
        self.function = ca.Function(
            function_name(name, "lie"), [x, o], [phi, lf, lg.T], ["x", "o"], ["phi", "Lf", "Lg"]
        )
        self._maps: dict[int, ca.Function] = {}
        self._phi_fn = ca.Function(
            function_name(name, "expr"), [x, o], [self.base_phi], ["x", "o"], ["phi"]
        )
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
            (self.system, self.obstacle, self._phi_fn, self.robot_only, self.name, self.lift),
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
    lift: float | None = None,
) -> SafetyIndex:
    phi = phi_fn(system.state, obstacle.state)
    return SafetyIndex(system, obstacle, phi, robot_only=robot_only, name=name, lift=lift)
