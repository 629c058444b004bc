"""A safety filter that looks ahead: the one-step filter's answer, kept only where a
backup plan from the next state keeps the one-step filter able to act over a horizon.

A one-step filter (SSA, CBF) asks only that the next step keep each row's decrease. Among
several moving obstacles that is not enough: the robot can walk into a pocket that then
closes, where no control meets every obstacle's row at once. :class:`PredictiveFilter`
checks, before it applies a control ``u0``, a plan: ``u0``, then a backup behaviour
(braking, fleeing, a fixed heading, or one you write; its control clipped to the control
set) for the rest of a horizon of N steps, the obstacles moved by their motion model. The
plan holds where, at every predicted state ``x_1 .. x_N``:

- the one-step filter has a safe control: the backup's control, or one of a fixed grid
  (each control at its bounds or 0), meets every row it would impose there,
  ``L_f phi_i + L_g phi_i u <= -eta_i phi_i``;
- optionally (``keep_distance``) every obstacle is that far from the robot, plus the
  growth ``a_max (k dt)^2 / 2`` of the constant-velocity prediction's error for obstacles
  that accelerate at most ``a_max`` (``obstacle_acceleration``);
- at ``x_N`` with ``terminal="clear"``, besides, no obstacle row is constrained at all.

The search returns the first control whose plan holds, in this order: the one-step
filter's answer ``u1`` with each backup; each backup's own first control passed through
the one-step filter; each backup's own first control as it is (the continuation of the
plan found one step before, which the gatekeeper argument needs: a plan that held at
``t`` holds from ``t + 1`` for ``N - 1`` steps if the prediction was exact). None holding
is reported as "no plan" (status ``"infeasible"``) and ``u1``, the one-step filter's
answer, is applied.

The plan is a proof under the motion model, not beyond it: obstacles that are not sensed
(the sensing range must cover what can reach the robot within the horizon), that
accelerate more than ``a_max`` or that appear (respawn) are outside it. The plans are
CasADi functions (``mapaccum`` over the horizon) here; :meth:`PredictiveFilter.compile`
runs the same plans in C (``safefilter.predictive_codegen``).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigurationError
from .filters.base import SafetyFilter
from .result import FilterResult

if TYPE_CHECKING:
    from .rollout import Rollout

Plan = Literal["kept", "modified", "backup", "none"]
PLANS: tuple[Plan, ...] = ("kept", "modified", "backup", "none")
_STATUS_OF = {
    "kept": "passthrough",
    "modified": "projected",
    "backup": "projected",
    "none": "infeasible",
}
BIG = 1e30
"""The margin of a row that is not constrained (or an obstacle slot that is empty)."""
FAR = 1e3
"""How far from the robot an empty obstacle slot is put (its rows are never constrained)."""
MIXES = (0.5, 0.0)
"""The share of ``u1`` in the mixed first controls tried per backup (0: the backup's own)."""


@dataclass(frozen=True)
class Backup:
    """A behaviour a plan switches to after its first control: a control law of the robot
    state and the obstacles. Build one with :meth:`brake`, :meth:`flee`, :meth:`heading`
    or :meth:`custom`; the law's control is clipped to the control set at every step.
    """

    name: str
    kind: str
    angle: float = 0.0
    law_fn: ca.Function | None = field(default=None, compare=False)

    @classmethod
    def brake(cls) -> Backup:
        """Bring the velocity to zero as fast as the control set allows (``u = -v/dt``)."""
        return cls("brake", "brake")

    @classmethod
    def flee(cls) -> Backup:
        """Accelerate at full authority away from the obstacles, each pushing with the
        inverse of its squared distance."""
        return cls("flee", "flee")

    @classmethod
    def heading(cls, degrees: float) -> Backup:
        """Accelerate at full authority toward a fixed direction (degrees, in the plane of
        the first two position coordinates)."""
        return cls(f"heading {degrees:g} deg", "heading", float(degrees))

    @classmethod
    def custom(cls, name: str, law: ca.Function) -> Backup:
        """Your law: a CasADi function ``(x (n), O (n_o x K), mask (K)) -> u (m)`` for the
        filter's slot count K (the compiled filter's ``max_obstacles``)."""
        if not isinstance(law, ca.Function) or law.n_in() != 3 or law.n_out() != 1:
            raise ConfigurationError(
                f"Backup.custom needs a CasADi Function (x, O, mask) -> u; got {law!r}."
            )
        return cls(str(name), "custom", law_fn=law)

    def law(self, pf: PredictiveFilter, x: ca.SX, obstacles: ca.SX, mask: ca.SX) -> ca.SX:
        """The law's control (before clipping) as a CasADi expression."""
        filt = pf.one_step
        system = filt.system
        m = system.n_u
        u_big = float(np.max(np.where(np.isfinite(system.u_max), system.u_max, 1.0)))
        if self.kind == "custom":
            assert self.law_fn is not None
            return ca.SX(self.law_fn(x, obstacles, mask))
        if self.kind == "heading":
            a = math.radians(self.angle)
            u = [u_big * math.cos(a), u_big * math.sin(a)] + [0.0] * (m - 2)
            return ca.SX(ca.DM(u[:m]))
        dim = filt.obstacle.dim if filt.obstacle is not None else m
        if self.kind == "brake":
            return -system.robot_velocity(dim)[:m] / pf.dt
        p = system.robot_position(dim)
        push = ca.SX.zeros(dim)
        assert filt.obstacle is not None
        pos_fn = filt.obstacle.kinematics_fn
        for j in range(obstacles.size2()):
            d = p - pos_fn(obstacles[:, j])[0]
            push += mask[j] * d / ca.fmax(ca.dot(d, d), 1e-12)
        n = ca.norm_2(push)
        toward = ca.if_else(n > 0, push / ca.fmax(n, 1e-300), -system.robot_velocity(dim))
        return (u_big * toward)[:m]


def default_backups() -> tuple[Backup, ...]:
    """Braking, fleeing, and the eight headings 0, 45, ... 315 degrees."""
    return (Backup.brake(), Backup.flee(), *(Backup.heading(45.0 * i) for i in range(8)))


@dataclass(frozen=True)
class PredictiveResult(FilterResult):
    """A :class:`FilterResult` with the plan behind it.

    ``status`` is ``"passthrough"`` where u_ref itself passes (plan ``"kept"``),
    ``"projected"`` where the control was changed and a plan passes, ``"infeasible"``
    where no plan passes (``u`` is then the one-step filter's answer). ``phi``, ``active``,
    ``slack`` and ``conflict`` are the one-step filter's at this state.

    Attributes:
        plan: "kept", "modified" (the one-step answer, or a mix of it with a backup's
            first control), "backup" (the backup's own first control) or "none".
        backup: the name of the backup that completes the plan (None for "none").
        margin: the plan's smallest margin (>= 0: it holds); for "none", that of the
            plan from the one-step answer with the first backup.
        binding: the obstacle (its place among those passed) whose constraint comes
            closest along the plan; None where no obstacle row or distance binds.
        one_step_status: the one-step filter's status at this state (its "infeasible":
            no control meets every row now).
    """

    plan: Plan = "kept"
    backup: str | None = None
    margin: float = BIG
    binding: int | None = None
    one_step_status: str = "passthrough"

    @property
    def safety_intervened(self) -> bool:
        """u_ref changed while some row was constrained (as for the one-step filter), or
        to start a backup's plan."""
        return self.status != "passthrough" and (bool(self.active.any()) or self.plan == "backup")


@dataclass(frozen=True)
class _Pieces:
    x: ca.SX
    o: ca.SX
    mask: ca.SX
    k: ca.SX
    fx: ca.SX
    gx: ca.SX
    o_next: ca.SX
    firsts: list[ca.SX]
    here: list[ca.SX]
    end: list[ca.SX]


class PredictiveFilter:
    """The one-step filter, looking ahead: see the module docstring.

    Args:
        one_step: the filter whose rows a plan must keep (an uncompiled
            :class:`~safefilter.SafetyFilter`, SSA or CBF; CLFs and costs are used for its
            own answer, not in the plan).
        backups: the behaviours tried after the first control, in order (default:
            :func:`default_backups`).
        horizon: N, the steps a plan must hold (>= 1).
        dt: the time between steps: the plan steps the robot by ``x + dt (f + g u)``
            and the obstacles by ``o + dt o_dot``.
        keep_distance: if given, every obstacle must also stay this far from the robot
            along the plan (and the prediction's error growth: ``obstacle_acceleration``).
        obstacle_acceleration: ``a_max``, the bound on the obstacles' acceleration beyond
            their motion model (0: exact).
        terminal: "feasible" or "clear" (see the module docstring).
    """

    def __init__(
        self,
        one_step: SafetyFilter,
        backups: Sequence[Backup] | None = None,
        horizon: int = 10,
        dt: float = 1.0,
        keep_distance: float | None = None,
        obstacle_acceleration: float = 0.0,
        terminal: str = "feasible",
    ) -> None:
        if not isinstance(one_step, SafetyFilter):
            raise ConfigurationError(
                f"PredictiveFilter needs an uncompiled SSA, CBF or other SafetyFilter as its "
                f"one-step filter; got {type(one_step).__name__}. (Compile the predictive "
                "filter itself: PredictiveFilter(SSA(...)).compile().)"
            )
        if one_step.obstacle is None:
            raise ConfigurationError(
                "PredictiveFilter predicts obstacles, but the one-step filter has no "
                "per-obstacle index."
            )
        self.one_step = one_step
        self.system = one_step.system
        self.backups = tuple(default_backups() if backups is None else backups)
        if not self.backups or not all(isinstance(b, Backup) for b in self.backups):
            raise ConfigurationError(
                f"backups must be a non-empty sequence of Backup; got {backups!r}. Make "
                "them with Backup.brake(), Backup.flee(), Backup.heading(degrees) or "
                "Backup.custom(name, function), or leave backups out for the defaults."
            )
        if len({b.name for b in self.backups}) != len(self.backups):
            names = [b.name for b in self.backups]
            raise ConfigurationError(
                f"backups must have distinct names (a result names the backup it used); "
                f"got {names}."
            )
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ConfigurationError(f"horizon must be an integer >= 1; got {horizon!r}.")
        if not dt > 0 or not math.isfinite(dt):
            raise ConfigurationError(f"dt must be positive and finite; got {dt!r}.")
        if keep_distance is not None and not keep_distance >= 0:
            raise ConfigurationError(f"keep_distance must be >= 0 or None; got {keep_distance!r}.")
        if not obstacle_acceleration >= 0:
            raise ConfigurationError(
                f"obstacle_acceleration must be >= 0; got {obstacle_acceleration!r}."
            )
        if terminal not in ("feasible", "clear"):
            raise ConfigurationError(f"terminal must be 'feasible' or 'clear'; got {terminal!r}.")
        needs_2d = [b.name for b in self.backups if b.kind == "heading"]
        if needs_2d and self.system.n_u < 2:
            raise ConfigurationError(f"backups {needs_2d} need at least two controls.")
        self.horizon, self.dt = horizon, float(dt)
        self.keep_distance = None if keep_distance is None else float(keep_distance)
        self.obstacle_acceleration = float(obstacle_acceleration)
        self.terminal = terminal
        self.n_obstacle = one_step.n_obstacle
        self._box_check()
        self._plans: dict[int, tuple[tuple[ca.Function, ...], ca.Function]] = {}
        self._stages: dict[int, ca.Function] = {}

    def _box_check(self) -> None:
        x = self.system.state
        lower, a_in, upper = self.system.input_constraint_fn(x)
        a = np.array(ca.DM(ca.evalf(a_in))) if a_in.is_constant() else None
        m = self.system.n_u
        if a_in.size1() and (a is None or a.shape != (m, m) or not np.allclose(a, np.eye(m))):
            raise ConfigurationError(
                "PredictiveFilter clips backup controls to the control set, so the input "
                "constraints must be bounds on each control (lower <= u <= upper, the "
                "identity matrix); this system's are general rows."
            )

    # -- the plan functions ------------------------------------------------------------
    def plan_functions(self, slots: int) -> tuple[tuple[ca.Function, ...], ca.Function]:
        """For ``slots`` obstacle slots: per backup, the plan ``(x, O, mask, u0) ->
        margins`` (one per obstacle slot, its distance, then one for the one-step filter's
        rows; the plan holds where every one is >= 0), and the backups' first controls
        ``(x, O, mask) -> U`` (m x backups, clipped to the control set)."""
        if slots not in self._plans:
            self._plans[slots] = self._build(slots)
        return self._plans[slots]

    def _clip(self, x: ca.SX, u: ca.SX) -> ca.SX:
        lower, a_in, upper = self.system.input_constraint_fn(x)
        lo: Any = ca.DM(self.system.u_min)
        hi: Any = ca.DM(self.system.u_max)
        if a_in.size1():
            lo, hi = ca.fmax(lo, lower), ca.fmin(hi, upper)
        return ca.fmin(ca.fmax(u, lo), hi)

    def _grid(self) -> list[NDArray[np.float64]]:
        """The controls tried, besides the plan's own, as witnesses that the one-step filter
        has a safe control: every combination of each control's bounds and 0 (none for
        more than 3 controls or unbounded ones)."""
        lo, hi = self.system.u_min, self.system.u_max
        m = self.system.n_u
        if m > 3 or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            return [np.zeros(m)]
        levels = [(lo[i], 0.0, hi[i]) for i in range(m)]
        return [np.array(c) for c in itertools.product(*levels)]

    def _feasibility(
        self, x: ca.SX, o: ca.SX, mask: ca.SX, witnesses: list[ca.SX], slots: int
    ) -> tuple[ca.SX, ca.SX]:
        """How well the best of ``witnesses`` meets every row the one-step filter would
        impose at (x, O): ``max_c min_i -(L_f phi_i + L_g phi_i c + eta_i phi_i)`` over
        the constrained rows (>= 0: the one-step filter has a safe control there), and
        the largest phi of the obstacle rows (< 0: none is constrained)."""
        filt = self.one_step
        decays = filt.row_decays(slots)
        rows: list[tuple[ca.SX, ca.SX, ca.SX]] = []  # (constrained, L_f + eta phi, L_g)
        top = ca.SX(-BIG)
        r = 0
        for index in filt.obstacle_indices:
            for j in range(slots):
                phi, lf, lg = index.function(x, o[:, j])
                on = mask[j] > 0
                rows.append(
                    (on if filt.constrain_all else ca.logic_and(on, phi >= 0),
                     lf + decays[r] * phi, lg)
                )  # fmt: skip
                top = ca.fmax(top, ca.if_else(on, phi, -BIG))
                r += 1
        for sidx in filt.state_indices:
            phi_s, lf_s, lg_s = sidx.function(x)
            for i in range(phi_s.size1()):
                on = ca.SX(1) if filt.constrain_all else phi_s[i] >= 0
                rows.append((on, lf_s[i] + decays[r] * phi_s[i], lg_s[i, :].T))
                r += 1
        best = ca.SX(-BIG)
        for c in witnesses:
            worst = ca.SX(BIG)
            for on, base, lg in rows:
                worst = ca.fmin(worst, ca.if_else(on, -(base + ca.dot(lg, c)), BIG))
            best = ca.fmax(best, worst)
        return best, top

    def _pieces(self, slots: int) -> _Pieces:
        """The plans' symbolic parts for ``slots`` obstacle slots, at a state ``x`` (the
        system's own symbols), obstacles ``O``, their ``mask`` and the step ``k``."""
        sysm, obst = self.system, self.one_step.obstacle
        assert obst is not None
        o_dot = ca.Function("o_dot", [obst.state], [obst.state_dot])
        x = sysm.state  # the system's own symbols: its expressions (position, ...) use them
        o = ca.SX.sym("O", self.n_obstacle, slots)
        mask, k = ca.SX.sym("mask", slots), ca.SX.sym("k")
        firsts = [self._clip(x, b.law(self, x, o, mask)) for b in self.backups]
        grid = [self._clip(x, ca.SX(c)) for c in self._grid()]
        fx, gx = sysm.dynamics_fn(x)
        o_next = ca.horzcat(*(o[:, j] + self.dt * o_dot(o[:, j]) for j in range(slots)))
        dist = []
        p = sysm.robot_position(obst.dim)
        grow = 0.5 * self.obstacle_acceleration * (k * self.dt) ** 2
        for j in range(slots):
            if self.keep_distance is None:
                dist.append(ca.SX(BIG))
                continue
            d = ca.norm_2(p - obst.kinematics_fn(o[:, j])[0]) - self.keep_distance - grow
            dist.append(ca.if_else(mask[j] > 0, d, BIG))
        here, end = [], []
        for u_b in firsts:
            # the one-step filter has a safe control here: the backup's, or one of the grid's
            feasible, top = self._feasibility(x, o, mask, [u_b, *grid], slots)
            here.append(ca.vertcat(*dist, feasible))  # the margins at this state
            clear = ca.vertcat(*dist, ca.fmin(feasible, -top))
            end.append(here[-1] if self.terminal == "feasible" else clear)
        return _Pieces(x, o, mask, k, fx, gx, o_next, firsts, here, end)

    def _build(self, slots: int) -> tuple[tuple[ca.Function, ...], ca.Function]:
        n, m, n_o, big_n = self.system.n_x, self.system.n_u, self.n_obstacle, self.horizon
        pc = self._pieces(slots)
        x, o, mask, k, fx, gx, o_next = pc.x, pc.o, pc.mask, pc.k, pc.fx, pc.gx, pc.o_next
        run = ca.SX.sym("run", slots + 1)  # the margins so far: per slot, then feasibility
        u_in = ca.SX.sym("u_in", m)
        acc = ca.vertcat(x, ca.vec(o), run)
        first = ca.Function(  # u0 from the state now: no check (the filter's own answer)
            "pf_first", [acc, u_in],
            [ca.vertcat(x + self.dt * (fx + gx @ u_in), ca.vec(o_next), run)],
        )  # fmt: skip
        plans = []
        for j, u_b in enumerate(pc.firsts):
            x_next = x + self.dt * (fx + gx @ u_b)
            step = ca.Function(
                f"pf_step_{j}", [acc, mask, k],
                [ca.vertcat(x_next, ca.vec(o_next), ca.fmin(run, pc.here[j]))],
            )  # fmt: skip
            finish = ca.Function(f"pf_end_{j}", [acc, mask, k], [ca.fmin(run, pc.end[j])])
            mx, mo, mm, mu = (
                ca.MX.sym("x", n), ca.MX.sym("O", n_o, slots), ca.MX.sym("mask", slots),
                ca.MX.sym("u0", m),
            )  # fmt: skip
            a = first(ca.vertcat(mx, ca.vec(mo), ca.MX(ca.DM.ones(slots + 1) * BIG)), mu)
            if big_n > 1:  # steps 1 .. N-1 (a loop in the generated C), then the end at N
                roll = step.mapaccum(f"pf_roll_{j}", big_n - 1)
                a = roll(a, ca.repmat(mm, 1, big_n - 1), ca.DM([list(range(1, big_n))]))
                a = a[:, big_n - 2]
            plans.append(
                ca.Function(
                    f"pf_plan_{j}",
                    [mx, mo, mm, mu],
                    [finish(a, mm, big_n)],
                    ["x", "O", "mask", "u0"],
                    ["margins"],
                )  # fmt: skip
            )
        laws = ca.Function(
            "pf_laws_fn", [x, o, mask], [ca.horzcat(*pc.firsts)], ["x", "O", "mask"], ["U"]
        )
        return tuple(plans), laws

    def rollout(
        self,
        x: ArrayLike,
        obstacles: ArrayLike | None,
        u0: ArrayLike,
        backup: str | int = 0,
    ) -> Rollout:
        """The plan that starts with ``u0`` and goes on with ``backup`` (its name or its
        place in ``backups``), step by step: the predicted states and obstacles and the
        margins at each step (:class:`Rollout`), to see where and why a plan fails.
        ``rollout(x, obstacles, result.u, result.backup).margin`` is ``result.margin``."""
        from .rollout import rollout

        return rollout(self, x, obstacles, u0, backup)

    # -- the call ----------------------------------------------------------------------
    def __call__(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None
    ) -> PredictiveResult:
        return self.filter(x, obstacles, u_ref)

    def filter(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None
    ) -> PredictiveResult:
        """The one-step filter's answer where a plan from it holds, else a backup's first
        control (through the one-step filter) whose plan holds; arguments as for
        :meth:`SafetyFilter.filter`."""
        start = time.perf_counter()
        one = self.one_step.filter(x, obstacles, u_ref)  # checks the inputs, naming a bad one
        xa, oa, _ = self.one_step.check_inputs(x, obstacles)
        k = oa.shape[0]
        o, mask = padded(oa, self.n_obstacle)
        plans, laws = self.plan_functions(len(mask))

        def margins(j: int, u0: NDArray[np.float64]) -> NDArray[np.float64]:
            return np.asarray(plans[j](xa, o.T, mask, u0), dtype=np.float64).reshape(-1)

        def backup_firsts() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
            refs = np.asarray(laws(xa, o.T, mask), dtype=np.float64).reshape(
                -1, len(plans), order="F"
            )
            passed = [self.one_step.filter(xa, oa, refs[:, j]).u for j in range(len(plans))]
            return np.array(passed), refs.T

        code, j, u, mg = search(margins, backup_firsts, one.u, len(plans))
        low = mg[:k]
        bind = int(np.argmin(low)) if k and low.min() < BIG else -1
        out = np.concatenate([[mg.min(), bind], mg])
        return self._result(
            one, code, j, np.array(u, dtype=float), out, time.perf_counter() - start
        )

    def _result(
        self,
        one: FilterResult,
        code: int,
        j: int,
        u: NDArray[np.float64],
        out: NDArray,
        elapsed: float,
    ) -> PredictiveResult:
        """The result: ``out`` holds the plan's smallest margin, the binding slot (-1:
        none) and the margins, as the C code's ``pf_single`` writes them."""
        plan: Plan = "kept" if code == 1 and one.status == "passthrough" else PLANS[code]
        if u is not one.u:
            u.setflags(write=False)
        res = PredictiveResult.__new__(PredictiveResult)
        d = res.__dict__
        d.update(one.__dict__)  # phi, active, slack, rows, clf, a conflict
        d["u"], d["solve_time"], d["plan"], d["one_step_status"] = u, elapsed, plan, one.status
        d["status"] = _STATUS_OF[plan]
        d["backup"] = None if code == 3 else self.backups[j].name
        d["margin"] = float(out[0])
        d["binding"] = None if out[1] < 0 else int(out[1])
        return res

    def compile(self, max_obstacles: int = 8, **options: Any) -> Any:
        """The filter in C (see :mod:`safefilter.predictive_codegen`): the one-step filter
        compiled with ``max_obstacles`` slots and the plans beside it."""
        from .predictive_codegen import compile_predictive

        return compile_predictive(self, max_obstacles, **options)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_plans"] = {}  # CasADi functions: rebuilt on the other side
        state["_stages"] = {}
        return state


def padded(
    obstacles: NDArray[np.float64], n_o: int, slots: int | None = None
) -> tuple[NDArray, NDArray]:
    """The obstacles in ``slots`` slots (default ``max(K, 1)``; an empty slot zeros) and the
    slots' mask."""
    k = obstacles.shape[0]
    n = max(k, 1) if slots is None else slots
    o, mask = np.zeros((n, n_o)), np.zeros(n)
    o[:k], mask[:k] = obstacles, 1.0
    return o, mask


def _law(fn: ca.Function, x: NDArray, o: NDArray, mask: NDArray) -> NDArray[np.float64]:
    return np.asarray(fn(x, o.T, mask), dtype=float).reshape(-1)


def search(
    margins: Callable[[int, NDArray[np.float64]], NDArray[np.float64]],
    backup_firsts: Callable[[], tuple[NDArray[np.float64], NDArray[np.float64]]],
    u1: NDArray[np.float64],
    backups: int,
) -> tuple[int, int, NDArray[np.float64], NDArray[np.float64]]:
    """The search of the module docstring (the C code runs the same one): returns the
    plan's code (an index of :data:`PLANS`; "modified" for u1 itself), the backup, the
    first control and the plan's margins. ``margins(j, u0)`` evaluates backup j's plan
    from first control u0; ``backup_firsts()`` gives each backup's own first control as
    the one-step filter passes it, (backups, m)."""
    first = None
    for j in range(backups):
        mg = margins(j, u1)
        if mg.min() >= 0.0:
            return 1, j, u1, mg
        if first is None:
            first = mg  # reported where no plan holds
    filtered, raw = backup_firsts()
    for firsts in (filtered, raw):
        for j in range(backups):
            mg = margins(j, firsts[j])
            if mg.min() >= 0.0:
                return 2, j, firsts[j], mg
    assert first is not None
    return 3, 0, u1, first
