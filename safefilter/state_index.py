"""State indices: constraint rows ``phi_i(x) <= 0`` in the robot state alone.

A joint limit, a workspace box, a speed limit or a cruise-control headway involves no
obstacle: its rows are constrained once per call, whatever the obstacles. Each row has
its own Lie derivatives (derived once, symbolically), and each row of relative degree
two is lifted to ``phi_i + k phi_i_dot`` with the ``k`` the user gives (see
:mod:`safefilter.index`)::

    box = StateIndex.box(system, p, p_min, p_max, lift=1.0)   # rows p - p_max, p_min - p
    CBF([obstacle_index, box], gamma=3.0)(x, obstacles, u_ref)
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import IndexDefinitionError
from .index import check_lifts, function_name, lie_rows, phi_or_h
from .systems import ControlAffineSystem


class StateIndex:
    """Rows ``phi_i(x) <= 0`` of the robot state, each one constraint of the filter.

    Args:
        system: the robot.
        rows: an ``SX`` column (or a list of scalar expressions) in ``system.state``.
        lift: None (every row of relative degree one), a positive ``k`` (every row is of
            relative degree two and is lifted to ``phi + k phi_dot``), or one entry per
            row (None for the rows of relative degree one).
        name: names the index in messages and in ``FilterResult.active_rows``.

    Raises:
        IndexDefinitionError: no rows, a row that is not scalar, uses other symbols
            (obstacle symbols belong in a :class:`~safefilter.SafetyIndex`) or ignores
            the state.
        RelativeDegreeError: a row's ``L_g phi`` is identically zero and it has no lift,
            a lift on a row of relative degree one, or relative degree above two.
        ConfigurationError: a lift that is not a positive number, or a list of lifts of
            the wrong length.
    """

    per_obstacle = False
    """Fixed rows, constrained once per call (a :class:`SafetyIndex` gives one per obstacle)."""

    def __init__(
        self,
        system: ControlAffineSystem,
        rows: ca.SX | Sequence[ca.SX] | None = None,
        *,
        h: ca.SX | Sequence[ca.SX] | None = None,
        lift: float | Sequence[float | None] | None = None,
        name: str = "state",
    ) -> None:
        self.system = system
        self.name = name
        base = _rows(phi_or_h(rows, h, f"state index {name!r}"), name)
        x = system.state
        allowed = {s.name() for s in ca.symvar(x)}
        for i in range(base.size1()):
            extra = sorted({s.name() for s in ca.symvar(base[i])} - allowed)
            if extra:
                raise IndexDefinitionError(
                    f"state index {name!r} row {i} uses symbols {extra} that are not the "
                    "system state; an index of the obstacle state is a SafetyIndex, and "
                    "parameters must be numbers before the index is built."
                )
            if not ca.depends_on(base[i], x):
                raise IndexDefinitionError(
                    f"state index {name!r} row {i} ({base[i]}) does not depend on the robot "
                    "state, so no control can change it; drop it or write it in system.state."
                )
        self.base_phi = base
        self.lifts = check_lifts(lift, base.size1(), f"state index {name!r}")
        self.phi, self.lf, self.lg = lie_rows(base, system, self.lifts, f"state index {name!r}")
        self.function = ca.Function(
            function_name(name, "lie"),
            [x],
            [self.phi, self.lf, self.lg],
            ["x"],
            ["phi", "Lf", "Lg"],
        )

    def __reduce__(self) -> tuple:
        """Pickle by the system, the rows as a serialised CasADi function and the lifts."""
        fn = ca.Function(function_name(self.name, "rows"), [self.system.state], [self.base_phi])
        return (_rebuild, (self.system, fn, self.lifts, self.name))

    @property
    def n_rows(self) -> int:
        """Constraint rows this index adds to a filter."""
        return int(self.phi.size1())

    def evaluate(
        self, x: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """phi (R,), L_f phi (R,) and L_g phi (R, m) at ``x``."""
        phi, lf, lg = self.function(x)
        r, m = self.n_rows, self.system.n_u
        return (
            np.asarray(phi, dtype=float).reshape(r),
            np.asarray(lf, dtype=float).reshape(r),
            np.asarray(lg, dtype=float).reshape(r, m),
        )

    def row(self, i: int) -> StateIndex:
        """Row ``i`` alone, as constrained (lifted where it is): for per-row claims."""
        return StateIndex(self.system, self.phi[i], name=f"{self.name}[{i}]")

    def undefined_message(self, x: NDArray[np.float64], row: int, values: str) -> str:
        """Why row ``row`` is not finite at ``x``."""
        return (
            f"state index {self.name!r} row {row} or its derivatives are not finite at "
            f"x={x.tolist()} ({values}): the index is undefined at this state; check its "
            "expression for a division by zero or a function outside its domain."
        )

    @classmethod
    def box(
        cls,
        system: ControlAffineSystem,
        expr: ca.SX,
        lower: ArrayLike,
        upper: ArrayLike,
        **kwargs: object,
    ) -> StateIndex:
        """Rows ``expr - upper`` then ``lower - expr``: keep ``lower <= expr <= upper``.

        ``lower`` and ``upper`` are numbers or one per entry of ``expr``; an infinite bound
        adds no row.
        """
        e = ca.SX(expr)
        if e.size2() != 1:
            e = ca.vec(e)
        n = e.size1()
        lo = np.broadcast_to(np.asarray(lower, dtype=float), (n,))
        hi = np.broadcast_to(np.asarray(upper, dtype=float), (n,))
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
            raise IndexDefinitionError(
                f"box bounds must be numbers with lower <= upper; got lower={lo.tolist()}, "
                f"upper={hi.tolist()}."
            )
        rows = [e[i] - hi[i] for i in range(n) if np.isfinite(hi[i])]
        rows += [lo[i] - e[i] for i in range(n) if np.isfinite(lo[i])]
        return cls(system, rows, **kwargs)  # type: ignore[arg-type]


def _rows(rows: object, name: str) -> ca.SX:
    if isinstance(rows, (list, tuple)):
        if not rows:
            raise IndexDefinitionError(
                f"state index {name!r} has no rows; pass at least one expression phi_i(x)."
            )
        parts = []
        for i, r in enumerate(rows):
            e = ca.SX(r)
            if e.shape != (1, 1):
                raise IndexDefinitionError(
                    f"state index {name!r} row {i} must be a scalar expression; got shape "
                    f"{e.shape}. Pass a column, or a list of scalars."
                )
            parts.append(e)
        return ca.vertcat(*parts)
    try:
        e = ca.SX(rows)  # type: ignore[call-overload]
    except (NotImplementedError, TypeError, RuntimeError):
        raise IndexDefinitionError(
            f"state index {name!r}: rows must be CasADi SX expressions in system.state; got "
            f"{rows!r:.80}."
        ) from None
    if e.numel() == 0:
        raise IndexDefinitionError(
            f"state index {name!r} has no rows; pass at least one expression phi_i(x)."
        )
    if e.size2() != 1:
        if e.size1() == 1:
            e = e.T
        else:
            raise IndexDefinitionError(
                f"state index {name!r}: rows must be a column (R x 1) of expressions; got "
                f"shape {e.shape}."
            )
    return e


def _rebuild(
    system: ControlAffineSystem, fn: ca.Function, lifts: list[float | None], name: str
) -> StateIndex:
    return StateIndex(system, fn(system.state), lift=lifts, name=name)
