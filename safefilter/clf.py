"""Control Lyapunov functions beside the barriers: track as well as stay safe.

A CLF ``V(x) >= 0`` asks for ``V_dot <= -gamma(V)``. Beside the barrier rows it enters
the filter's QP relaxed, so that it can always be met and never overrides safety::

    minimize_{u, delta}  1/2 |u - u_ref|^2  (or 1/2 u^T H u + F(x)^T u)  +  1/2 p delta^2
    subject to           L_f V + L_g V u <= -gamma(V) + delta          (each CLF: its delta)
                         every barrier row, exact and hard;  u in U(x)

``delta`` is free, as in cbfpy (at the optimum it is never below 0: a smaller one only
tightens its row), so the CLF rows never make the problem infeasible, and the barrier
rows and the control set are the filter's own: the safe set of controls is the same with
a CLF as without (a CLF chooses among the safe controls, ``verify.laws`` checks it). The
QP is solved in the
variables ``(u, s)`` with ``s = sqrt(p / h) delta`` (``h`` the largest eigenvalue of ``H``,
1 without a cost), where its metric is ``diag(H / h, I)``: the same exact solver, its
certificates and its compiled form.

A CLF of relative degree two (``L_g V`` identically zero) is lifted as an index is,
``V + k V_dot`` (``lift=k``), which is cbfpy's ``V_2`` with ``gamma_2(V) = V / k``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigurationError, IndexDefinitionError
from .index import check_lifts, function_name, is_real_number, lie_rows
from .systems import ControlAffineSystem

Rate = float | Callable[[ca.SX], ca.SX]


def _foreign_symbols(expr: ca.SX, system: ControlAffineSystem) -> list[str]:
    """The symbols of ``expr`` that are not the system's state, by name."""
    state = {s.name() for s in ca.symvar(system.state)}
    return sorted({s.name() for s in ca.symvar(expr)} - state)


class CLF:
    """A control Lyapunov function ``V(x)`` the filter drives down, relaxed.

    Args:
        system: the robot.
        V: a scalar ``SX`` expression in ``system.state`` (the target is part of it:
            ``(v - v_des)**2`` tracks ``v_des``).
        rate: ``gamma`` in ``V_dot <= -gamma(V)``: a positive number (``gamma(V) = rate V``,
            exponential convergence) or a function of the ``SX`` V returning an ``SX``
            (``lambda v: 2 * ca.sqrt(v)``, say).
        penalty: ``p``, the weight of the relaxation ``1/2 p delta^2``: larger tracks
            harder, never at the barriers' cost.
        lift: for a V of relative degree two, constrain ``V + lift * V_dot``.
        name: names the CLF in messages.

    Raises:
        IndexDefinitionError: V is not a scalar expression of the state alone, or ignores it.
        RelativeDegreeError: ``L_g V`` is identically zero and no lift was given (and the
            like, as for an index).
        ConfigurationError: a rate, penalty or lift that is not a positive number (or the
            rate not a function giving an ``SX``).
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        V: ca.SX,
        *,
        rate: Rate = 1.0,
        penalty: float = 100.0,
        lift: float | None = None,
        name: str = "clf",
    ) -> None:
        self.system, self.name = system, name
        what = f"CLF {name!r}"
        v = ca.SX(V)
        if v.numel() != 1:
            raise IndexDefinitionError(f"{what}: V must be a scalar expression; got {v.shape}.")
        extra = _foreign_symbols(v, system)
        if extra:
            raise IndexDefinitionError(
                f"{what} uses symbols {extra} that are not the system state; write the target "
                "into V as numbers ((v - 24)**2), or build one CLF per target."
            )
        if not ca.depends_on(v, system.state):
            raise IndexDefinitionError(f"{what} ({v}) does not depend on the state.")
        if not is_real_number(penalty) or not (np.isfinite(penalty) and penalty > 0):
            raise ConfigurationError(
                f"{what}: penalty must be a finite positive number; got {penalty!r}."
            )
        self.penalty = float(penalty)
        self._v0 = v
        (self.lift,) = check_lifts(lift, 1, what)
        self.V, self.lf, self.lg = lie_rows(v, system, [self.lift], what)
        self.rate = rate
        if is_real_number(rate):
            if not (np.isfinite(rate) and rate > 0):
                raise ConfigurationError(f"{what}: rate must be positive and finite; got {rate!r}.")
            gamma = float(rate) * self.V
        elif callable(rate):
            gamma = rate(self.V)
            if not isinstance(gamma, (ca.SX, float, int)) or ca.SX(gamma).numel() != 1:
                raise ConfigurationError(
                    f"{what}: rate(V) must give one SX expression of V; got {gamma!r:.60}."
                )
            gamma = ca.SX(gamma)
        else:
            raise ConfigurationError(
                f"{what}: rate must be a positive number or a function of V; got {rate!r}."
            )
        self.gamma = gamma
        self.function = ca.Function(
            function_name(name, "clf"), [system.state], [self.V, self.lf, self.lg, self.gamma]
        )

    def evaluate(self, x: ArrayLike) -> tuple[float, float, NDArray[np.float64], float]:
        """``(V, L_f V, L_g V, gamma(V))`` at state ``x``."""
        v, lf, lg, g = self.function(np.asarray(x, dtype=float))
        return float(v), float(lf), np.asarray(lg, dtype=float).reshape(-1), float(g)

    def __reduce__(self) -> tuple:
        """Pickle by what defines it (a rate given as a function must itself pickle)."""
        v0 = ca.Function.serialize(ca.Function("v", [self.system.state], [self._v0]))
        return (_rebuild, (self.system, v0, self.rate, self.penalty, self.lift, self.name))


def _rebuild(
    system: ControlAffineSystem, v0: str, rate: Rate, penalty: float, lift: float | None, name: str
) -> CLF:
    expr = ca.Function.deserialize(v0)(system.state)
    return CLF(system, expr, rate=rate, penalty=penalty, lift=lift, name=name)


class QuadraticCost:
    """The objective ``1/2 u^T H u + F(x)^T u`` in place of ``1/2 |u - u_ref|^2`` (cbfpy's
    ``H`` and ``F``): the filter then takes no reference control (``u_ref=None``).

    Args:
        system: the robot.
        H: a constant symmetric positive definite ``m x m`` matrix (or a positive number:
            that times the identity).
        F: an ``SX`` expression in ``system.state`` with ``m`` entries, or ``m`` numbers.
    """

    def __init__(self, system: ControlAffineSystem, H: ArrayLike, F: Any) -> None:
        m = system.n_u
        h = np.asarray(H, dtype=float)
        h = h * np.eye(m) if h.ndim == 0 else h
        if h.shape != (m, m) or not np.all(np.isfinite(h)) or not np.allclose(h, h.T):
            raise ConfigurationError(
                f"QuadraticCost: H must be a finite symmetric {m}x{m} matrix (or a number); "
                f"got {np.asarray(H)!r:.80}."
            )
        eig = np.linalg.eigvalsh(h)
        if eig.min() <= 0:
            raise ConfigurationError(
                f"QuadraticCost: H must be positive definite; its eigenvalues are {eig.tolist()}."
            )
        f = ca.SX(F) if isinstance(F, ca.SX) else ca.SX(np.asarray(F, dtype=float).reshape(-1, 1))
        f = ca.vec(f)
        if f.numel() != m:
            raise ConfigurationError(f"QuadraticCost: F must have {m} entries; got {f.numel()}.")
        extra = _foreign_symbols(f, system)
        if extra:
            raise IndexDefinitionError(
                f"QuadraticCost: F uses symbols {extra} that are not the system state."
            )
        self.system, self.H, self.F = system, h, f
        self.scale = float(eig.max())
        """h, the largest eigenvalue of H: the QP's metric is H / h."""
        self.u0 = ca.mtimes(ca.DM(-np.linalg.inv(h)), f)
        """The cost's unconstrained minimiser ``-H^-1 F(x)``: the QP's reference control."""
        self.function = ca.Function("cost_u0", [system.state], [self.u0])

    def __reduce__(self) -> tuple:
        f = ca.Function.serialize(ca.Function("F", [self.system.state], [self.F]))
        return (_rebuild_cost, (self.system, self.H, f))

    def reference(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``-H^-1 F(x)``, the control the cost alone would choose."""
        return np.asarray(self.function(x), dtype=float).reshape(-1)


def _rebuild_cost(system: ControlAffineSystem, h: NDArray[np.float64], f: str) -> QuadraticCost:
    return QuadraticCost(system, h, ca.Function.deserialize(f)(system.state))


def clf_list(clf: object, system: ControlAffineSystem, what: str) -> tuple[CLF, ...]:
    """None, one CLF or a sequence of them, as a tuple, each on ``system``."""
    if clf is None:
        return ()
    items = [clf] if isinstance(clf, CLF) else list(clf)  # type: ignore[call-overload]
    for i, c in enumerate(items):
        if not isinstance(c, CLF):
            raise ConfigurationError(
                f"{what}: clf entry {i} is {type(c).__name__}, not a CLF; build it with "
                "CLF(system, V, rate=..., penalty=...)."
            )
        if c.system is not system:
            raise ConfigurationError(
                f"{what}: CLF {c.name!r} is built on another system than the indices; build "
                "both on one ControlAffineSystem."
            )
    return tuple(items)


def relaxation_scale(clfs: Sequence[CLF], cost: QuadraticCost | None) -> NDArray[np.float64]:
    """``sqrt(p / h)`` per CLF: ``delta = s / sqrt(p / h)`` for the QP's variable ``s``."""
    h = 1.0 if cost is None else cost.scale
    return np.sqrt(np.array([c.penalty for c in clfs]) / h)
