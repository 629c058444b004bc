"""The one result type every filter returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

Status = Literal["passthrough", "projected", "infeasible"]


class RowLabel(NamedTuple):
    """One constraint row of a filter: which index (its ``name`` and its position in
    ``filter.indices``), which of its rows, and which obstacle (None for a state index)."""

    name: str
    position: int
    row: int
    obstacle: int | None


@dataclass(frozen=True)
class RowLayout:
    """How a filter's rows are ordered in ``phi`` and ``active``.

    First every per-obstacle index, one row per obstacle passed in (index by index, the
    obstacles in the order given), then every state index's rows. With one per-obstacle
    index and nothing else this is one row per obstacle, as the paper has it.

    Attributes:
        obstacle_indices: (name, position in ``filter.indices``) of each per-obstacle index.
        state_indices: (name, position, rows) of each state index.
    """

    obstacle_indices: tuple[tuple[str, int], ...]
    state_indices: tuple[tuple[str, int, int], ...]
    bounds: tuple[tuple[str, int], ...] = ()
    """The control box's finite sides, as the hard rows order them: ("u_max", j) for each
    bounded control, then ("u_min", j) (to name a conflict's members)."""

    @property
    def state_rows(self) -> int:
        """Rows of the state indices together."""
        return sum(r for _, _, r in self.state_indices)

    def size(self, k: int) -> int:
        """Rows with ``k`` obstacles."""
        return len(self.obstacle_indices) * k + self.state_rows

    def labels(self, k: int) -> tuple[RowLabel, ...]:
        """Every row's label, in order, with ``k`` obstacles."""
        out = [RowLabel(name, pos, 0, j) for name, pos in self.obstacle_indices for j in range(k)]
        out += [
            RowLabel(name, pos, i, None) for name, pos, r in self.state_indices for i in range(r)
        ]
        return tuple(out)

    def decode_conflict(self, raw: tuple[NDArray[np.float64], int]) -> Conflict:
        """The compiled filter's conflict, its members named: ``raw`` is the C code's
        rows (each row's id, multiplier, b and A over the controls; ids count the buffer
        rows of ``slots`` obstacle slots per index, the state rows, then the hard rows)
        and ``slots``."""
        table, slots = raw
        k_rows = len(self.obstacle_indices) * slots
        state = [(name, pos, i) for name, pos, r in self.state_indices for i in range(r)]
        members: list[RowLabel | BoundLabel] = []
        for rid in table[:, 0].astype(np.int64):
            if rid < k_rows:
                name, pos = self.obstacle_indices[rid // slots]
                members.append(RowLabel(name, pos, 0, int(rid % slots)))
            elif rid < k_rows + len(state):
                name, pos, i = state[rid - k_rows]
                members.append(RowLabel(name, pos, i, None))
            else:
                h = int(rid - k_rows - len(state))
                members.append(
                    BoundLabel(*self.bounds[h])
                    if h < len(self.bounds)
                    else BoundLabel("input", h - len(self.bounds))
                )
        return Conflict(tuple(members), table[:, 3:].copy(), table[:, 2].copy(), table[:, 1].copy())

    def obstacles_of(self, n_rows: int) -> int:
        """The obstacle count ``k`` that gives ``n_rows`` rows."""
        p = len(self.obstacle_indices)
        return (n_rows - self.state_rows) // p if p else 0


class BoundLabel(NamedTuple):
    """A row of the control set U(x): ``kind`` "u_max" or "u_min" (the box, on control
    ``entry``) or "input" (row ``entry`` of the state-dependent input constraints, upper
    sides first, then lower ones)."""

    kind: str
    entry: int


@dataclass(frozen=True)
class Conflict:
    """Why no safe control exists: rows that alone admit no control, and the proof.

    ``members`` names each row: a :class:`RowLabel` for a safety row (which index, row and
    obstacle), a :class:`BoundLabel` for a row of the control set. ``A u <= b`` are those
    rows; ``multipliers`` ``y > 0`` prove that no ``u`` meets them all (Farkas: ``y A =
    0`` while ``y b < 0``, so any ``u`` would give ``0 = y A u <= y b < 0``). The set is
    irreducible: dropping any one member leaves rows some control meets. At most ``m +
    1`` members for ``m`` controls.
    """

    members: tuple[RowLabel | BoundLabel, ...]
    A: NDArray[np.float64]
    b: NDArray[np.float64]
    multipliers: NDArray[np.float64]

    @property
    def obstacles(self) -> int:
        """How many of the members are obstacle rows (0: state rows and bounds alone)."""
        return sum(isinstance(m, RowLabel) and m.obstacle is not None for m in self.members)

    def proof(self) -> tuple[float, float]:
        """``(|y A|, y b)``: the certificate holds where the first is round-off (relative
        to ``|y| |A|``) and the second is below 0."""
        y = self.multipliers
        return float(np.abs(y @ self.A).max()), float(y @ self.b)

    def __str__(self) -> str:
        names = []
        for member in self.members:
            if isinstance(member, RowLabel):
                where = f", obstacle {member.obstacle}" if member.obstacle is not None else ""
                names.append(f"{member.name} row {member.row}{where}")
            else:
                names.append(f"{member.kind}[{member.entry}]")
        return "no control meets these together: " + "; ".join(names)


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
        phi: phi of every row (lifted where the index lifts it): with one per-obstacle
            index, one per obstacle passed in, shape (K,); in general the order of
            :class:`RowLayout` (``rows``).
        active: which rows were constrained, same shape as ``phi``.
        solve_time: wall-clock seconds spent in the call.
        rows: the filter's row layout, which names each row (``active_rows``); None only
            for results made by hand.
        clf: for a filter with CLFs (:mod:`safefilter.clf`), shape (3, CLFs): per CLF
            ``V(x)``, the decrease asked for ``gamma(V)``, and the relaxation
            ``delta >= 0`` the answer used (``V_dot <= -gamma(V) + delta``; 0 where the
            CLF is met as asked), also as ``clf_value``, ``clf_rate`` and
            ``clf_relaxation``; None without CLFs.
    """

    u: NDArray[np.float64]
    status: Status
    slack: float
    phi: NDArray[np.float64]
    active: NDArray[np.bool_]
    solve_time: float
    rows: RowLayout | None = field(default=None, repr=False, compare=False)
    clf: NDArray[np.float64] | None = None
    _conflict = None  # an infeasible result's conflict: a Conflict, or the C code's rows

    def __post_init__(self) -> None:
        for arr in (self.u, self.phi, self.active, self.clf):
            if arr is not None:
                arr.setflags(write=False)

    @property
    def conflict(self) -> Conflict | None:
        """Where the result is "infeasible": the rows that alone admit no control, named
        and proved (:class:`Conflict`; minimal: drop any one and some control meets the
        rest); None otherwise, and for the probabilistic shield, whose "infeasible" is
        its own score's verdict, not rows. The compiled filter reports the rows and
        decodes them here, when asked."""
        raw = self._conflict
        if raw is None or isinstance(raw, Conflict):
            return raw
        assert self.rows is not None
        decoded = self.rows.decode_conflict(raw)
        object.__setattr__(self, "_conflict", decoded)
        return decoded

    @property
    def clf_value(self) -> NDArray[np.float64] | None:
        """V(x) of each CLF (None without CLFs)."""
        return None if self.clf is None else self.clf[0]

    @property
    def clf_rate(self) -> NDArray[np.float64] | None:
        """gamma(V), the decrease each CLF asked for (None without CLFs)."""
        return None if self.clf is None else self.clf[1]

    @property
    def clf_relaxation(self) -> NDArray[np.float64] | None:
        """delta, the relaxation each CLF's row used (None without CLFs)."""
        return None if self.clf is None else self.clf[2]

    @classmethod
    def _from_fresh(
        cls,
        u: NDArray[np.float64],
        status: Status,
        slack: float,
        phi: NDArray[np.float64],
        active: NDArray[np.bool_],
        solve_time: float,
        rows: RowLayout | None = None,
        clf: NDArray[np.float64] | None = None,
        conflict: tuple[NDArray[np.float64], int] | None = None,
    ) -> FilterResult:
        """The compiled filter's hot path: fields set directly, arrays made read-only.

        The arrays must be fresh (owned by nobody else); no other checks are made.
        """
        u.setflags(write=False)
        phi.setflags(write=False)
        active.setflags(write=False)
        obj = cls.__new__(cls)
        obj.__dict__.update(
            u=u,
            status=status,
            slack=slack,
            phi=phi,
            active=active,
            solve_time=solve_time,
            rows=rows,
            clf=clf,
        )
        if conflict is not None:
            obj.__dict__["_conflict"] = conflict
        return obj

    @property
    def row_labels(self) -> tuple[RowLabel, ...]:
        """The label of every row of ``phi`` and ``active`` (see :class:`RowLayout`)."""
        if self.rows is None:
            return tuple(RowLabel("phi", 0, 0, j) for j in range(self.phi.size))
        return self.rows.labels(self.rows.obstacles_of(self.phi.size))

    @property
    def active_rows(self) -> list[RowLabel]:
        """The constrained rows, by index name, row and obstacle."""
        return [lab for lab, on in zip(self.row_labels, self.active, strict=True) if on]

    @property
    def intervened(self) -> bool:
        """True when the filter changed the reference control (for any reason)."""
        return self.status != "passthrough"

    @property
    def safety_intervened(self) -> bool:
        """True when the filter changed u_ref while some row was constrained.

        A u_ref that only leaves the control set (the robot at its speed limit pushing
        on, no obstacle near) comes back ``"projected"`` onto U(x), but that is the
        control set, not safety: ``intervened`` is True and this is False. This is what
        the paper's authors count (their filter acts only when some phi > 0), and what
        ``envs.SafetyFilterWrapper`` counts as an intervention.
        """
        return self.status != "passthrough" and bool(self.active.any())
