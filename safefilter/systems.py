"""Control-affine robot systems and obstacle models, as CasADi expressions.

A :class:`ControlAffineSystem` is ``x_dot = f(x) + g(x) u`` with a box on ``u`` and,
optionally, state-dependent linear input constraints ``lower(x) <= A(x) u <= upper(x)``.
An :class:`ObstacleModel` is an obstacle state ``o`` and its time derivative ``o_dot``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigurationError, NotControlAffineError

InputConstraint = tuple[ca.SX, ca.SX, ca.SX]
"""One block ``(lower(x), A(x), upper(x))`` meaning ``lower <= A u <= upper``."""


def _symbol(value: object, what: str) -> ca.SX:
    if not isinstance(value, ca.SX) or not value.is_valid_input() or value.size2() != 1:
        raise ConfigurationError(
            f"{what} must be a column of CasADi SX symbols, e.g. casadi.SX.sym('x', 4); "
            f"got {value!r}. MX and expressions are not accepted here."
        )
    return value


def _column(expr: Any, rows: int, what: str) -> ca.SX:
    e = ca.SX(expr)
    if e.size2() != 1 and e.size1() == 1:
        e = e.T
    if e.shape != (rows, 1):
        raise ConfigurationError(f"{what} must have shape ({rows}, 1); got {e.shape}.")
    return e


def _bounds(values: ArrayLike, m: int, what: str) -> NDArray[np.float64]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.size == 1 and m > 1:
        arr = np.full(m, float(arr[0]))
    if arr.shape != (m,):
        raise ConfigurationError(f"{what} must be {m} numbers (one per control); got {values!r}.")
    open_side = -np.inf if what == "u_min" else np.inf
    if np.any(np.isnan(arr)) or np.any(np.isinf(arr) & (arr != open_side)):
        raise ConfigurationError(
            f"{what} must be {m} numbers, each finite or {open_side} (an unbounded "
            f"control); got {values!r}."
        )
    return arr


class ControlAffineSystem:
    """A control-affine system ``x_dot = f(x) + g(x) u`` with a bounded control set.

    The control set is ``U(x) = {u : u_min <= u <= u_max, lower(x) <= A(x) u <= upper(x)}``.

    Args:
        state: the state symbols, an ``SX`` column of size n.
        f: drift, an ``SX`` expression of shape (n, 1) in ``state``.
        g: input matrix, an ``SX`` expression of shape (n, m) in ``state``.
        u_min: the control box's lower bounds, m numbers (a scalar is broadcast).
        u_max: its upper bounds, likewise.
        input_constraints: blocks ``(lower(x), A(x), upper(x))``; ``lower`` or ``upper``
            entries may be ``-inf`` / ``inf`` for one-sided rows.
        position: the robot's position as an expression of the state, used by
            distance-based indices; default: the first ``dim`` entries of the state.
        velocity: its velocity, likewise; default: the position's rate of change under
            ``f``.
        control: the control symbols (created when omitted).
    """

    def __init__(
        self,
        state: ca.SX,
        f: ca.SX,
        g: ca.SX,
        u_min: ArrayLike,
        u_max: ArrayLike,
        *,
        input_constraints: Sequence[InputConstraint] = (),
        position: ca.SX | None = None,
        velocity: ca.SX | None = None,
        control: ca.SX | None = None,
        name: str = "system",
    ) -> None:
        self.state = _symbol(state, "state")
        n = self.state.size1()
        self.f = _column(f, n, "f")
        g = ca.SX(g)
        if g.size1() != n or g.size2() < 1:
            raise ConfigurationError(f"g must have shape ({n}, m) with m >= 1; got {g.shape}.")
        self.g = g
        m = g.size2()
        self.control = ca.SX.sym("u", m) if control is None else _symbol(control, "control")
        if self.control.size1() != m:
            raise ConfigurationError(
                f"control has {self.control.size1()} entries but g has {m} columns."
            )
        for what, expr in (("f", self.f), ("g", self.g)):
            if ca.depends_on(expr, self.control):
                raise NotControlAffineError(
                    f"{what} depends on the control symbols; f and g must be functions of the "
                    "state only (use ControlAffineSystem.from_dynamics to split x_dot)."
                )
        self.u_min = _bounds(u_min, m, "u_min")
        self.u_max = _bounds(u_max, m, "u_max")
        if np.any(self.u_min > self.u_max):
            raise ConfigurationError(
                f"u_min {self.u_min} exceeds u_max {self.u_max}; swap or fix the bounds."
            )
        self.name = name
        self._init_input_constraints(input_constraints)
        self.position = position
        self.velocity = velocity
        self.dynamics_fn = ca.Function(
            f"{name}_dynamics", [self.state], [self.f, self.g], ["x"], ["f", "g"]
        )

    def __reduce__(self) -> tuple:
        """Pickle by one CasADi function of every expression (serialised by CasADi)."""
        x, u = self.state, self.control
        none = ca.SX(0, 1)
        exprs = [
            self.f,
            self.g,
            *self.input_constraint_fn(x),
            none if self.position is None else ca.SX(self.position),
            none if self.velocity is None else ca.SX(self.velocity),
        ]
        fn = ca.Function("system_expressions", [x, u], exprs)
        flags = (self.position is not None, self.velocity is not None)
        return (_rebuild_system, (fn, self.u_min, self.u_max, flags, self.name))

    def _init_input_constraints(self, blocks: Sequence[InputConstraint]) -> None:
        m = self.n_u
        lows, mats, ups = [], [], []
        for i, block in enumerate(blocks):
            if len(block) != 3:
                raise ConfigurationError(
                    f"input_constraints[{i}] must be (lower(x), A(x), upper(x)); got {block!r}."
                )
            a = ca.SX(block[1])
            if a.size2() != m:
                raise ConfigurationError(
                    f"input_constraints[{i}]: A has {a.size2()} columns, the control has {m}."
                )
            r = a.size1()
            low = _column(block[0], r, f"input_constraints[{i}] lower")
            up = _column(block[2], r, f"input_constraints[{i}] upper")
            for part in (low, a, up):
                if ca.depends_on(part, self.control):
                    raise NotControlAffineError(
                        f"input_constraints[{i}] depends on the control; lower, A and upper "
                        "must be functions of the state only (write A(x) u explicitly as A)."
                    )
            lows.append(low)
            mats.append(a)
            ups.append(up)
        r_total = sum(a.size1() for a in mats)
        self.n_input_constraints = r_total
        if r_total:
            low_all, a_all, up_all = ca.vertcat(*lows), ca.vertcat(*mats), ca.vertcat(*ups)
        else:
            low_all, a_all, up_all = ca.SX(0, 1), ca.SX(0, m), ca.SX(0, 1)
        self.input_constraint_fn = ca.Function(
            f"{self.name}_input_constraints",
            [self.state],
            [low_all, a_all, up_all],
            ["x"],
            ["lower", "A", "upper"],
        )

    @classmethod
    def from_dynamics(
        cls,
        state: ca.SX,
        control: ca.SX,
        x_dot: ca.SX,
        u_min: ArrayLike,
        u_max: ArrayLike,
        **kwargs: object,
    ) -> ControlAffineSystem:
        """Split ``x_dot(x, u)`` into ``f(x) + g(x) u``, checking control-affinity.

        ``g`` is the symbolic Jacobian of ``x_dot`` with respect to ``u``; the system is
        control-affine exactly when ``g`` does not depend on ``u``.

        Raises:
            NotControlAffineError: naming the rows of ``x_dot`` that are not affine in u.
        """
        x = _symbol(state, "state")
        u = _symbol(control, "control")
        xd = _column(x_dot, x.size1(), "x_dot")
        g = ca.jacobian(xd, u)
        bad = [i for i in range(xd.size1()) if ca.depends_on(g[i, :], u)]
        if bad:
            rows = ", ".join(f"x_dot[{i}] = {xd[i]}" for i in bad)
            raise NotControlAffineError(
                f"x_dot is not affine in the control: {rows}. Rewrite the dynamics as "
                "f(x) + g(x) u, e.g. by moving the nonlinearity into the state "
                "(dynamic extension) or by choosing another control variable."
            )
        f = ca.substitute(xd, u, ca.SX.zeros(u.size1()))
        return cls(x, f, g, u_min, u_max, control=u, **kwargs)  # type: ignore[arg-type]

    @property
    def n_x(self) -> int:
        """Number of states."""
        return int(self.state.size1())

    @property
    def n_u(self) -> int:
        """Number of controls."""
        return int(self.g.size2())

    def robot_position(self, dim: int) -> ca.SX:
        """The robot's position expression (``dim`` entries)."""
        if self.position is not None:
            return _column(self.position, dim, "position")
        if dim > self.n_x:
            raise ConfigurationError(f"the state has {self.n_x} entries, fewer than dim={dim}.")
        return self.state[:dim]

    def robot_velocity(self, dim: int) -> ca.SX:
        """The robot's velocity expression: given, or the rate of the position under f."""
        if self.velocity is not None:
            return _column(self.velocity, dim, "velocity")
        pos = self.robot_position(dim)
        return ca.jtimes(pos, self.state, self.f)

    @classmethod
    def double_integrator(
        cls,
        dim: int = 2,
        u_max: float = 0.04,
        v_max: float | None = 0.02,
        dt: float = 1.0,
        one_step: bool = False,
    ) -> ControlAffineSystem:
        """The n-dimensional double integrator, state (p, v), control the acceleration.

        Defaults are the paper's filter: ``|u_i| <= 0.04`` and the next-step velocity
        bound ``-v_max <= v + dt u <= v_max`` (omit with ``v_max=None``).

        ``one_step=False`` is the continuous model ``x_dot = (v, u)``. ``one_step=True``
        is the model the paper's authors filtered with, ``x_dot = (v + dt u, u)``: the
        one-step (``dt``) discretisation of the environment's step, in which the control
        already moves the position in the step it is applied (``p <- p + v + dt u``), so
        ``L_g phi`` gains a position term. Velocity for the index is ``v`` in both.
        """
        if dim < 1 or u_max <= 0 or dt <= 0 or (v_max is not None and v_max <= 0):
            raise ConfigurationError(
                f"double_integrator needs dim >= 1 and positive u_max, v_max, dt; got "
                f"dim={dim}, u_max={u_max}, v_max={v_max}, dt={dt}."
            )
        x = ca.SX.sym("x", 2 * dim)
        u = ca.SX.sym("u", dim)
        p, v = x[:dim], x[dim:]
        blocks: list[InputConstraint] = []
        if v_max is not None:
            blocks.append(((-v_max - v) / dt, ca.SX.eye(dim), (v_max - v) / dt))
        return cls.from_dynamics(
            x,
            u,
            ca.vertcat(v + dt * u if one_step else v, u),
            -u_max,
            u_max,
            input_constraints=blocks,
            position=p,
            velocity=v,
            name=f"double_integrator{dim}d" + ("_one_step" if one_step else ""),
        )

    @classmethod
    def unicycle(cls, a_max: float = 1.0, omega_max: float = 1.0) -> ControlAffineSystem:
        """The dynamic unicycle: state (px, py, heading, speed), control (a, omega)."""
        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u", 2)
        theta, speed = x[2], x[3]
        heading = ca.vertcat(ca.cos(theta), ca.sin(theta))
        return cls.from_dynamics(
            x,
            u,
            ca.vertcat(speed * heading, u[1], u[0]),
            [-a_max, -omega_max],
            [a_max, omega_max],
            position=x[:2],
            velocity=speed * heading,
            name="unicycle",
        )


class ObstacleModel:
    """An obstacle's state ``o`` and its time derivative ``o_dot(o)``.

    Args:
        state: an ``SX`` column of symbols (one row of the ``obstacles`` array).
        state_dot: the time derivative of ``state`` assumed by the filter.
        position: an expression of ``state``; default: its first ``dim`` entries.
        velocity: an expression of ``state``; default: the position's rate under
            ``state_dot``.
    """

    def __init__(
        self,
        state: ca.SX,
        state_dot: ca.SX,
        *,
        position: ca.SX | None = None,
        velocity: ca.SX | None = None,
        dim: int = 2,
        name: str = "obstacle",
    ) -> None:
        self.state = _symbol(state, "obstacle state")
        self.state_dot = _column(state_dot, self.state.size1(), "obstacle state_dot")
        if dim > self.state.size1():
            raise ConfigurationError(
                f"obstacle dim={dim} exceeds its state size {self.state.size1()}."
            )
        self.dim = dim
        self.position = self.state[:dim] if position is None else _column(position, dim, "position")
        self.velocity = (
            ca.jtimes(self.position, self.state, self.state_dot)
            if velocity is None
            else _column(velocity, dim, "velocity")
        )
        self.name = name
        self.kinematics_fn = ca.Function(
            f"{name}_kinematics",
            [self.state],
            [self.position, self.velocity],
            ["o"],
            ["position", "velocity"],
        )

    def __reduce__(self) -> tuple:
        """Pickle by one CasADi function of its expressions (serialised by CasADi)."""
        fn = ca.Function(
            "obstacle_expressions", [self.state], [self.state_dot, self.position, self.velocity]
        )
        return (_rebuild_obstacle, (fn, self.dim, self.name))

    @property
    def n_o(self) -> int:
        """Number of entries in one obstacle's state (columns of the obstacle array)."""
        return int(self.state.size1())

    @classmethod
    def constant_velocity(cls, dim: int = 2) -> ObstacleModel:
        """Obstacle state (p, v) with p_dot = v, v_dot = 0."""
        o = ca.SX.sym("o", 2 * dim)
        return cls(
            o,
            ca.vertcat(o[dim:], ca.SX.zeros(dim)),
            position=o[:dim],
            velocity=o[dim:],
            dim=dim,
            name=f"constant_velocity{dim}d",
        )


def _rebuild_system(
    fn: ca.Function,
    u_min: NDArray[np.float64],
    u_max: NDArray[np.float64],
    flags: tuple[bool, bool],
    name: str,
) -> ControlAffineSystem:
    x = ca.SX.sym("x", fn.size1_in(0))
    u = ca.SX.sym("u", fn.size1_in(1))
    f, g, low, a, up, pos, vel = fn(x, u)
    blocks = [(low, a, up)] if low.size1() else []
    return ControlAffineSystem(
        x,
        f,
        g,
        u_min,
        u_max,
        input_constraints=blocks,
        position=pos if flags[0] else None,
        velocity=vel if flags[1] else None,
        control=u,
        name=name,
    )


def _rebuild_obstacle(fn: ca.Function, dim: int, name: str) -> ObstacleModel:
    o = ca.SX.sym("o", fn.size1_in(0))
    state_dot, pos, vel = fn(o)
    return ObstacleModel(o, state_dot, position=pos, velocity=vel, dim=dim, name=name)
