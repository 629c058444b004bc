"""The call every filter shares: check the numbers, build the rows, project."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..clf import CLF, QuadraticCost, clf_list, relaxation_scale
from ..errors import (
    ConfigurationError,
    InputShapeError,
    InputTypeError,
    NonFiniteInputError,
    UndefinedIndexError,
)
from ..index import SafetyIndex, is_real_number
from ..qp import Constraints, conflicting_rows, project
from ..result import BoundLabel, Conflict, FilterResult, RowLabel, RowLayout
from ..state_index import StateIndex

if TYPE_CHECKING:
    from ..codegen import CompiledFilter

log = logging.getLogger("safefilter")


def _finite(name: str, arr: NDArray[np.float64]) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise NonFiniteInputError(
            f"{name} holds a non-finite value ({arr[tuple(bad)]}) at index {bad}; "
            "pass finite numbers (check the simulator or the policy output)."
        )


def as_real(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """``value`` as a float64 array; complex, string and object input is refused."""
    if value is None:
        raise InputTypeError(f"{name} is None; pass an array of numbers.")
    if isinstance(value, np.ma.MaskedArray):
        raise InputTypeError(
            f"{name} is a masked array, whose mask the filter cannot honour; pass "
            f"{name}.filled(value), or only the rows that are there."
        )
    try:
        arr = np.asarray(value)
    except ValueError as exc:  # ragged nested sequences
        raise InputShapeError(f"{name} is not a rectangular array of numbers: {exc}") from None
    if arr.dtype.kind == "c":
        raise InputTypeError(
            f"{name} is complex ({arr.dtype}); pass real numbers (take .real if the imaginary "
            "part is meant to be zero)."
        )
    if arr.dtype.kind not in "biuf":
        raise InputTypeError(
            f"{name} must hold real numbers; got dtype {arr.dtype} ({value!r:.80})."
        )
    return arr.astype(np.float64, copy=False)


Index = SafetyIndex | StateIndex
Indices = Index | Sequence[Index]


def index_list(indices: object, what: str) -> tuple[Index, ...]:
    """One index or a sequence of them, as a tuple; a clear error for anything else."""
    items: Any = [indices] if isinstance(indices, (SafetyIndex, StateIndex)) else indices
    try:
        items = list(items)  # type: ignore[call-overload]
    except TypeError:
        items = [indices]
    if not items:
        raise ConfigurationError(
            f"{what} got an empty list of indices; pass a SafetyIndex, a StateIndex, or a "
            "list with at least one of them."
        )
    for i, idx in enumerate(items):
        if not isinstance(idx, (SafetyIndex, StateIndex)):
            raise ConfigurationError(
                f"{what}: entry {i} of the indices is {type(idx).__name__} ({idx!r:.60}), not "
                "a SafetyIndex or StateIndex; build it with SafetyIndex(system, obstacle, phi) "
                "or StateIndex(system, rows)."
            )
    system = items[0].system
    for i, idx in enumerate(items):
        if any(other is idx for other in items[:i]):
            raise ConfigurationError(
                f"{what}: index {idx.name!r} appears twice in the list (entries "
                f"{[j for j, o in enumerate(items) if o is idx]}); pass each index once."
            )
        if idx.system is not system:
            raise ConfigurationError(
                f"{what}: index {i} ({idx.name!r}) is built on another system than index 0 "
                f"({items[0].name!r}); build every index of one filter on one "
                "ControlAffineSystem."
            )
    obstacle = [idx for idx in items if idx.per_obstacle]
    for idx in obstacle[1:]:
        if idx.obstacle.n_o != obstacle[0].obstacle.n_o:
            raise ConfigurationError(
                f"{what}: the per-obstacle indices {obstacle[0].name!r} and {idx.name!r} read "
                f"obstacle rows of {obstacle[0].obstacle.n_o} and {idx.obstacle.n_o} numbers; "
                "all per-obstacle indices of one filter see the same obstacle array."
            )
    return tuple(items)  # type: ignore[arg-type]


def gains(value: object, n: int, name: str, allow_zero: bool = False) -> tuple[float, ...]:
    """One gain per index: a single number for all, or one per index."""
    if is_real_number(value):
        values = [value] * n
    else:
        try:
            values = list(value)  # type: ignore[call-overload]
        except TypeError:
            raise ConfigurationError(
                f"{name} must be a number or one per index; got {value!r}."
            ) from None
        if len(values) != n:
            raise ConfigurationError(
                f"{name} has {len(values)} entries for {n} indices; give one per index (in "
                f"the order of the list) or a single number for all."
            )
    out = []
    for v in values:
        if not is_real_number(v) or not (np.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
            raise ConfigurationError(
                f"{name} must be {'nonnegative' if allow_zero else 'positive'} and finite; "
                f"got {value!r}."
            )
        out.append(float(v))
    return tuple(out)


class SafetyFilter:
    """Projects a reference control onto the controls that keep phi decreasing.

    A filter is built over one index or a list of them: each per-obstacle index
    (:class:`~safefilter.SafetyIndex`) gives one row per obstacle passed in, each state
    index (:class:`~safefilter.StateIndex`) its rows once; every row has its index's decay
    rate. Subclasses choose which rows are constrained (``constrain_all``), the decay rates
    and the QP metric; the call ``filter(x, obstacles, u_ref)`` (or ``filter.filter(...)``)
    is the same for all, and ``obstacles`` may be None when no index is per-obstacle.

    A filter holds no per-call state: one filter may be called from several threads at
    once. Filters pickle and deep-copy by what defines them (their CasADi functions are
    serialised), so process pools and Ray workers can each receive their own.
    """

    constrain_all: bool = False
    """Constrain every obstacle passed in (CBF) rather than those with phi >= 0 (SSA)."""

    def __init__(
        self,
        index: Indices,
        decay: float | Sequence[float],
        clf: CLF | Sequence[CLF] | None = None,
        cost: QuadraticCost | None = None,
    ) -> None:
        what = type(self).__name__
        self.indices = index_list(index, what)
        self.obstacle_indices: tuple[SafetyIndex, ...] = tuple(
            i for i in self.indices if isinstance(i, SafetyIndex)
        )
        self.state_indices: tuple[StateIndex, ...] = tuple(
            i for i in self.indices if isinstance(i, StateIndex)
        )
        self.index: Any = self.obstacle_indices[0] if self.obstacle_indices else self.indices[0]
        """The (first) per-obstacle index, else the first index."""
        self.system = self.indices[0].system
        self.obstacle = self.obstacle_indices[0].obstacle if self.obstacle_indices else None
        """The obstacle model of the per-obstacle indices; None when there are none."""
        self.n_obstacle = self.obstacle.n_o if self.obstacle is not None else 0
        self.decays = gains(decay, len(self.indices), "decay", allow_zero=True)
        # c in the safety rows L_f phi + L_g phi u <= -c phi, per index, then per row
        self.decay = self.decays[0] if len(set(self.decays)) == 1 else None
        """The decay rate when every index has the same one (else None: see ``decays``)."""
        pos = {id(idx): p for p, idx in enumerate(self.indices)}
        box = Constraints(
            np.zeros((0, self.system.n_u)), np.zeros(0), self.system.u_min, self.system.u_max,
            np.zeros((0, self.system.n_u)), np.zeros(0),
        )  # fmt: skip
        self.rows = RowLayout(
            tuple((i.name, pos[id(i)]) for i in self.obstacle_indices),
            tuple((i.name, pos[id(i)], i.n_rows) for i in self.state_indices),
            tuple(box.box_rows()),
        )
        self._obstacle_decay = np.array([self.decays[pos[id(i)]] for i in self.obstacle_indices])
        self._state_decay = np.array(
            [self.decays[pos[id(i)]] for i in self.state_indices for _ in range(i.n_rows)]
        )
        self.clfs = clf_list(clf, self.system, what)
        """The CLFs the filter tracks (:mod:`safefilter.clf`); () for a pure safety filter."""
        if cost is not None and not isinstance(cost, QuadraticCost):
            raise ConfigurationError(
                f"{what}: cost must be a QuadraticCost(system, H, F); got {type(cost).__name__}."
            )
        if cost is not None and cost.system is not self.system:
            raise ConfigurationError(
                f"{what}: the cost is built on another system than the indices."
            )
        self.cost = cost
        """The objective in place of |u - u_ref|^2 (then the call takes u_ref=None)."""
        self._s_scale = relaxation_scale(self.clfs, cost)

    def row_decays(self, k: int) -> NDArray[np.float64]:
        """The decay rate of every row with ``k`` obstacles (the order of :attr:`rows`)."""
        return np.concatenate([np.repeat(self._obstacle_decay, k), self._state_decay])

    def _select(self, phi: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Which rows get a constraint."""
        return np.ones(phi.shape, dtype=bool) if self.constrain_all else phi >= 0.0

    def metric(self, x: NDArray[np.float64], obstacles: NDArray[np.float64]) -> NDArray[np.float64]:
        """The QP's weight Q (identity: the Euclidean projection)."""
        del x, obstacles
        return np.eye(self.system.n_u)

    # -- the shared call ----------------------------------------------------------
    def check_inputs(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]:
        """Convert and validate; raise a clear error naming the bad value."""
        n, n_o, m = self.system.n_x, self.n_obstacle, self.system.n_u
        xa = as_real("x", x)
        if xa.shape != (n,):
            raise InputShapeError(f"x must have shape ({n},); got {xa.shape}.")
        if obstacles is None and self.obstacle_indices:
            raise InputShapeError(
                f"obstacles is None, but this filter has a per-obstacle index "
                f"({self.obstacle_indices[0].name!r}): None would drop its rows without a "
                f"word. Pass the sensed obstacles, shape (K, {n_o}), or np.zeros((0, {n_o})) "
                "for none."
            )
        oa = np.zeros((0, n_o)) if obstacles is None else as_real("obstacles", obstacles)
        if oa.shape == (0,):  # an empty list: no obstacles
            oa = oa.reshape(0, n_o)
        if not self.obstacle_indices:
            if oa.size:
                raise InputShapeError(
                    f"this filter has no per-obstacle index, so it takes no obstacles; got "
                    f"obstacles of shape {oa.shape}. Pass None (or add a SafetyIndex)."
                )
            oa = np.zeros((0, 0))
        if oa.ndim != 2 or oa.shape[1] != n_o:
            raise InputShapeError(
                f"obstacles must have shape (K, {n_o}) (one row per obstacle, K may be 0); "
                f"got {oa.shape}. For one obstacle pass obstacles[None, :]."
            )
        _finite("x", xa)
        _finite("obstacles", oa)
        ua = None
        if u_ref is not None:
            ua = as_real("u_ref", u_ref)
            if ua.shape != (m,):
                raise InputShapeError(f"u_ref must have shape ({m},); got {ua.shape}.")
            _finite("u_ref", ua)
        return xa, oa, ua

    def evaluate_index(
        self, x: NDArray[np.float64], obstacles: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """phi, L_f phi, L_g phi of every row (see :attr:`rows`); raises where one is not
        finite, naming the index, the row and the obstacle."""
        parts: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]] = []
        with np.errstate(over="ignore", invalid="ignore"):
            for idx in self.obstacle_indices:
                parts.append(idx.evaluate(x, obstacles))
            for sidx in self.state_indices:
                parts.append(sidx.evaluate(x))
        if len(parts) == 1:
            phi, lf, lg = parts[0]
        else:
            phi, lf, lg = (np.concatenate([p[i] for p in parts]) for i in range(3))
        bad = ~(np.isfinite(phi) & np.isfinite(lf) & np.all(np.isfinite(lg), axis=1))
        if np.any(bad):
            self._raise_undefined(int(np.argmax(bad)), x, obstacles, phi, lf, lg)
        return phi, lf, lg

    def _raise_undefined(
        self,
        row: int,
        x: NDArray[np.float64],
        obstacles: NDArray[np.float64],
        phi: NDArray[np.float64],
        lf: NDArray[np.float64],
        lg: NDArray[np.float64],
        slots: int | None = None,
    ) -> None:
        """UndefinedIndexError for ``row`` (``slots``: rows per per-obstacle index, when
        they are the compiled filter's slots rather than the obstacles)."""
        per = obstacles.shape[0] if slots is None else slots
        head = len(self.obstacle_indices) * per
        if row < head:
            idx, j = self.obstacle_indices[row // per], row % per
            where = f"obstacle {j}" if slots is None else f"obstacle slot {j}"
            if len(self.indices) > 1:
                where = f"index {idx.name!r}, {where}"
            raise UndefinedIndexError(
                idx.undefined_message(
                    x, obstacles[j], float(phi[row]), float(lf[row]), lg[row], where
                )
            )
        row -= head
        for sidx in self.state_indices:
            if row < sidx.n_rows:
                values = f"phi={phi[head + row]}, L_f phi={lf[head + row]}"
                raise UndefinedIndexError(sidx.undefined_message(x, row, values))
            row -= sidx.n_rows
        raise AssertionError("row out of range")  # pragma: no cover

    def constraints(
        self, x: ArrayLike, obstacles: ArrayLike | None, rows: ArrayLike | None = None
    ) -> tuple[Constraints, NDArray[np.float64], NDArray[np.bool_]]:
        """The rows the filter would impose at this state: ``(constraints, phi, active)``;
        with ``rows``, a mask over every row (the order of :attr:`rows`), those instead."""
        xa, oa, _ = self.check_inputs(x, obstacles)
        mask = None
        if rows is not None:
            mask = np.asarray(rows)
            n = self.rows.size(oa.shape[0])
            if mask.dtype != bool or mask.shape != (n,):
                raise ValueError(
                    f"rows must be a mask of {n} booleans, one per row of this call "
                    f"(in the order of filter.rows); got {rows!r}."
                )
        return self._constraints(xa, oa, mask)

    def _constraints(
        self,
        x: NDArray[np.float64],
        obstacles: NDArray[np.float64],
        rows: NDArray[np.bool_] | None = None,
    ) -> tuple[Constraints, NDArray[np.float64], NDArray[np.bool_]]:
        phi, lf, lg = self.evaluate_index(x, obstacles)
        active = self._select(phi) if rows is None else rows
        decay: Any = self.decay if self.decay is not None else self.row_decays(obstacles.shape[0])
        if self.decay is None:
            decay = decay[active]
        lower, a_in, upper = (
            np.asarray(v, dtype=float) for v in self.system.input_constraint_fn(x)
        )
        lower, upper = lower.reshape(-1), upper.reshape(-1)
        a_in = a_in.reshape(lower.size, self.system.n_u)
        has_up, has_low = np.isfinite(upper), np.isfinite(lower)
        c = Constraints(
            safety_A=lg[active],
            safety_b=-lf[active] - decay * phi[active],
            u_min=self.system.u_min,
            u_max=self.system.u_max,
            input_A=np.vstack([a_in[has_up], -a_in[has_low]]),
            input_b=np.concatenate([upper[has_up], -lower[has_low]]),
        )
        return c, phi, active

    def filter(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None
    ) -> FilterResult:
        """Project ``u_ref`` onto the safe controls at state ``x``.

        Args:
            x: robot state, shape (n,).
            obstacles: obstacle states, shape (K, n_o), K may be 0 (``np.zeros((0, n_o))``:
                none); None for a filter without per-obstacle indices (the only value it
                takes, and one a filter with them refuses).
            u_ref: reference control, shape (m,); None for a filter with a cost (the cost
                is its objective).
        """
        start = time.perf_counter()
        self._check_reference(u_ref)
        xa, oa, ua = self.check_inputs(x, obstacles, u_ref)
        c, phi, active = self._constraints(xa, oa)
        values = [lyapunov.evaluate(xa) for lyapunov in self.clfs]
        q, z_ref, cz = self._qp(xa, oa, ua, c, values)
        sol = project(q, z_ref, cz)
        m = self.system.n_u
        clf = None
        if self.clfs:
            clf = np.array(
                [[v[0] for v in values], [v[3] for v in values], sol.u[m:] / self._s_scale]
            )
        result = FilterResult(
            u=sol.u[:m].copy() if self.clfs else sol.u,
            status=sol.status,
            slack=sol.slack,
            phi=phi,
            active=active,
            solve_time=time.perf_counter() - start,
            rows=self.rows,
            clf=clf,
        )
        if sol.status == "infeasible":
            log.debug("no safe control at x=%s: slack %.3g", xa, sol.slack)
            object.__setattr__(result, "_conflict", self._conflict_of(c, oa.shape[0], active))
        return result

    def _check_reference(self, u_ref: object) -> None:
        if self.cost is None and u_ref is None:
            raise InputTypeError("u_ref is None; pass the reference control, shape (m,).")
        if self.cost is not None and u_ref is not None:
            raise InputTypeError(
                "this filter minimises its cost (QuadraticCost), so it takes no reference "
                "control: pass u_ref=None."
            )

    def _qp(
        self,
        x: NDArray[np.float64],
        obstacles: NDArray[np.float64],
        u_ref: NDArray[np.float64] | None,
        c: Constraints,
        values: list[tuple[float, float, NDArray[np.float64], float]] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], Constraints]:
        """The QP the call solves: its metric, its reference and its rows, over ``u`` or,
        with CLFs, over ``(u, s)`` (:mod:`safefilter.clf`; ``values``: each CLF's
        ``evaluate(x)``, where the caller has them)."""
        if self.cost is not None:
            u_ref, q = self.cost.reference(x), self.cost.H / self.cost.scale
        else:
            q = self.metric(x, obstacles)
        assert u_ref is not None
        if not self.clfs:
            return q, u_ref, c
        m, nc = self.system.n_u, len(self.clfs)
        rows = values if values is not None else [clf.evaluate(x) for clf in self.clfs]
        lg = np.array([r[2] for r in rows])
        rhs = np.array([-r[1] - r[3] for r in rows])
        pad = np.zeros((c.safety_b.size, nc))
        clf_rows = np.hstack([lg, -np.diag(1.0 / self._s_scale)])
        cz = Constraints(
            safety_A=np.hstack([c.safety_A.reshape(-1, m), pad]),
            safety_b=c.safety_b,
            u_min=np.concatenate([c.u_min, np.full(nc, -np.inf)]),
            u_max=np.concatenate([c.u_max, np.full(nc, np.inf)]),
            input_A=np.vstack(
                [np.hstack([c.input_A.reshape(-1, m), np.zeros((c.input_b.size, nc))]), clf_rows]
            ),
            input_b=np.concatenate([c.input_b, rhs]),
        )
        qz = np.zeros((m + nc, m + nc))
        qz[:m, :m], qz[m:, m:] = q, np.eye(nc)
        return qz, np.concatenate([u_ref, np.zeros(nc)]), cz

    def __call__(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None
    ) -> FilterResult:
        return self.filter(x, obstacles, u_ref)

    def conflict(self, x: ArrayLike, obstacles: ArrayLike | None) -> Conflict | None:
        """Why no safe control exists at state ``x``: the rows that alone admit no control,
        named and proved (:class:`~safefilter.result.Conflict`); None where some control
        meets every row the filter imposes there (its result is not "infeasible")."""
        xa, oa, _ = self.check_inputs(x, obstacles)
        c, _, active = self._constraints(xa, oa)
        return self._conflict_of(c, oa.shape[0], active)

    def _conflict_of(
        self, c: Constraints, k_obstacles: int, active: NDArray[np.bool_]
    ) -> Conflict | None:
        found = conflicting_rows(c)
        if found is None:
            return None
        rows, y = found
        safety = [self.rows.labels(k_obstacles)[i] for i in np.flatnonzero(active)]
        k, box = c.safety_b.size, c.box_rows()
        members: list[RowLabel | BoundLabel] = []
        for i in rows:
            if i < k:
                members.append(safety[i])
            elif i < k + len(box):
                members.append(BoundLabel(*box[i - k]))
            else:
                members.append(BoundLabel("input", int(i - k - len(box))))
        a = np.vstack([c.safety_A, c.hard_A])[rows]
        b = np.concatenate([c.safety_b, c.hard_b])[rows]
        return Conflict(tuple(members), a, b, y)

    def compile(self, max_obstacles: int = 8, **options: Any) -> CompiledFilter:
        """Generate, compile (cached) and load this filter as C; see :mod:`safefilter.codegen`.

        The compiled filter has the same call and results for up to ``max_obstacles``
        obstacles, and ``batch`` for many problems in one C call.
        """
        from ..codegen import compile_filter

        return compile_filter(self, max_obstacles, **options)
