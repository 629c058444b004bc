"""The call every filter shares: check the numbers, build the rows, project."""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputShapeError, InputTypeError, NonFiniteInputError, UndefinedIndexError
from ..index import SafetyIndex
from ..qp import Constraints, project
from ..result import FilterResult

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


class SafetyFilter:
    """Projects a reference control onto the controls that keep phi decreasing.

    Subclasses choose which obstacles are constrained (``constrain_all``), the decay rate
    and the QP metric; the call ``filter(x, obstacles, u_ref)`` (or ``filter.filter(...)``)
    is the same for all.

    A filter holds no per-call state: one filter may be called from several threads at
    once. Filters pickle and deep-copy by what defines them (their CasADi functions are
    serialised), so process pools and Ray workers can each receive their own.
    """

    constrain_all: bool = False
    """Constrain every obstacle passed in (CBF) rather than those with phi >= 0 (SSA)."""

    def __init__(self, index: SafetyIndex, decay: float) -> None:
        self.index = index
        self.system = index.system
        self.decay = float(decay)  # c in the safety rows L_f phi + L_g phi u <= -c phi

    def _select(self, phi: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Which obstacles get a constraint."""
        return np.ones(phi.shape, dtype=bool) if self.constrain_all else phi >= 0.0

    def metric(self, x: NDArray[np.float64], obstacles: NDArray[np.float64]) -> NDArray[np.float64]:
        """The QP's weight Q (identity: the Euclidean projection)."""
        del x, obstacles
        return np.eye(self.system.n_u)

    # -- the shared call ----------------------------------------------------------
    def check_inputs(
        self, x: ArrayLike, obstacles: ArrayLike, u_ref: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]:
        """Convert and validate; raise a clear error naming the bad value."""
        n, n_o, m = self.system.n_x, self.index.n_obstacle, self.system.n_u
        xa = as_real("x", x)
        if xa.shape != (n,):
            raise InputShapeError(f"x must have shape ({n},); got {xa.shape}.")
        oa = as_real("obstacles", obstacles)
        if oa.shape == (0,):  # an empty list: no obstacles
            oa = oa.reshape(0, n_o)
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
        """phi, L_f phi, L_g phi per obstacle; raises where they are not finite."""
        with np.errstate(over="ignore", invalid="ignore"):
            phi, lf, lg = self.index.evaluate(x, obstacles)
        bad = ~(np.isfinite(phi) & np.isfinite(lf) & np.all(np.isfinite(lg), axis=1))
        if np.any(bad):
            i = int(np.argmax(bad))
            raise UndefinedIndexError(
                self.index.undefined_message(
                    x, obstacles[i], float(phi[i]), float(lf[i]), lg[i], f"obstacle {i}"
                )
            )
        return phi, lf, lg

    def constraints(
        self, x: ArrayLike, obstacles: ArrayLike
    ) -> tuple[Constraints, NDArray[np.float64], NDArray[np.bool_]]:
        """The rows the filter would impose at this state: ``(constraints, phi, active)``."""
        xa, oa, _ = self.check_inputs(x, obstacles)
        return self._constraints(xa, oa)

    def _constraints(
        self, x: NDArray[np.float64], obstacles: NDArray[np.float64]
    ) -> tuple[Constraints, NDArray[np.float64], NDArray[np.bool_]]:
        phi, lf, lg = self.evaluate_index(x, obstacles)
        active = self._select(phi)
        lower, a_in, upper = (
            np.asarray(v, dtype=float) for v in self.system.input_constraint_fn(x)
        )
        lower, upper = lower.reshape(-1), upper.reshape(-1)
        a_in = a_in.reshape(lower.size, self.system.n_u)
        has_up, has_low = np.isfinite(upper), np.isfinite(lower)
        c = Constraints(
            safety_A=lg[active],
            safety_b=-lf[active] - self.decay * phi[active],
            u_min=self.system.u_min,
            u_max=self.system.u_max,
            input_A=np.vstack([a_in[has_up], -a_in[has_low]]),
            input_b=np.concatenate([upper[has_up], -lower[has_low]]),
        )
        return c, phi, active

    def filter(self, x: ArrayLike, obstacles: ArrayLike, u_ref: ArrayLike) -> FilterResult:
        """Project ``u_ref`` onto the safe controls at state ``x``.

        Args:
            x: robot state, shape (n,).
            obstacles: obstacle states, shape (K, n_o); K may be 0 (passthrough).
            u_ref: reference control, shape (m,).
        """
        start = time.perf_counter()
        xa, oa, ua = self.check_inputs(x, obstacles, u_ref)
        assert ua is not None
        c, phi, active = self._constraints(xa, oa)
        sol = project(self.metric(xa, oa), ua, c)
        if sol.status == "infeasible":
            log.debug("no safe control at x=%s: slack %.3g", xa, sol.slack)
        return FilterResult(
            u=sol.u,
            status=sol.status,
            slack=sol.slack,
            phi=phi,
            active=active,
            solve_time=time.perf_counter() - start,
        )

    def __call__(self, x: ArrayLike, obstacles: ArrayLike, u_ref: ArrayLike) -> FilterResult:
        return self.filter(x, obstacles, u_ref)

    def compile(self, max_obstacles: int = 8, **options: Any) -> CompiledFilter:
        """Generate, compile (cached) and load this filter as C; see :mod:`safefilter.codegen`.

        The compiled filter has the same call and results for up to ``max_obstacles``
        obstacles, and ``batch`` for many problems in one C call.
        """
        from ..codegen import compile_filter

        return compile_filter(self, max_obstacles, **options)
