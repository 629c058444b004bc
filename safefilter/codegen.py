"""Compile a filter to C: generate, compile (cached, see :mod:`safefilter.cache`), load, call.

``filter.compile(max_obstacles=M)`` generates with CasADi one C function that evaluates
phi, L_f phi and L_g phi for M obstacle slots, the input constraints and (for the
adapted SSA) the scatter matrix; it is compiled together with ``csrc/sf_filter.c``, the
QP, phase one and least-violating fallback of :mod:`safefilter.qp` written in C, and
loaded with ctypes. A call copies numbers into preallocated buffers and makes one C call.

Thread contract: the C code keeps no mutable state of its own (every scratch array is
on the caller's stack) and ctypes releases the GIL around each call, so separate compiled
filters, even of one filter and one library, run in parallel from separate threads. One
compiled filter used from several threads is safe too: its single call holds a lock
around its buffers, and ``batch`` allocates its own.
"""

from __future__ import annotations

import ctypes
import importlib.machinery
import importlib.util
import logging
import numbers
import os
import sys
import sysconfig
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .cache import CFLAGS, build_library, default_cache_dir, find_compiler, open_library
from .cache import fingerprint as build_fingerprint
from .errors import (
    CodegenError,
    CompileFailedError,
    EmptyControlSetError,
    InputShapeError,
    NonFiniteInputError,
    SolverError,
    UndefinedIndexError,
)
from .result import Conflict, FilterResult, RowLayout, Status

if TYPE_CHECKING:
    from .filters.base import SafetyFilter

log = logging.getLogger("safefilter.codegen")

STATUSES: tuple[Status, ...] = ("passthrough", "projected", "infeasible")
CASADI_VERSION = ca.CasadiMeta.version()
MAX_SLOTS = 1024
"""The most obstacle slots a compiled filter may have (its per-call scratch is on the stack:
about 0.2 MB at 1024 slots and 6 controls)."""
FILTER_CFLAGS = (*CFLAGS, "-O3", "-funroll-loops")
"""The filter's flags: the cache's, at -O3 with the solvers' short loops over the controls
unrolled (about 20% faster at 64 obstacles than -O2, ``benchmarks/filter_scaling.py``;
-std=c99 keeps floating point strict: no contraction, no reassociation)."""
SF_FAR = -5
"""The C code's request to solve a u_ref far outside the box with the exact method."""
__all__ = ["CFLAGS", "build_library", "default_cache_dir", "find_compiler"]


def _problem_function(filt: SafetyFilter, slots: int) -> ca.Function:
    system = filt.system
    x = system.state
    o = ca.SX.sym("O", filt.n_obstacle, slots)
    mask = ca.SX.sym("mask", slots)
    phis, lfs, lgs = [], [], []
    for index in filt.obstacle_indices:  # rows p * slots + j
        for j in range(slots):
            phi_j, lf_j, lg_j = index.function(x, o[:, j])
            phis.append(phi_j)
            lfs.append(lf_j)
            lgs.append(lg_j)
    for sidx in filt.state_indices:  # then the state rows
        phi_s, lf_s, lg_s = sidx.function(x)
        phis.append(phi_s.T)
        lfs.append(lf_s.T)
        lgs.append(lg_s.T)
    phi, lf, lg = ca.horzcat(*phis), ca.horzcat(*lfs), ca.horzcat(*lgs)
    lower, a_in, upper = system.input_constraint_fn(x)
    nc = len(filt.clfs)
    if nc:  # the QP's variables are (u, s): s the CLFs' scaled relaxations (safefilter.clf)
        lg = ca.vertcat(lg, ca.SX.zeros(nc, lg.size2()))
        v, lfv, lgv, gamma = (
            ca.vertcat(*p) for p in zip(*(c.function(x) for c in filt.clfs), strict=True)
        )
        a_in = ca.vertcat(
            ca.horzcat(a_in, ca.SX.zeros(a_in.size1(), nc)),
            ca.horzcat(lgv, ca.SX(ca.DM(-np.diag(1.0 / filt._s_scale)))),
        )
        lower = ca.vertcat(lower, ca.SX(ca.DM.ones(nc) * -np.inf))
        upper = ca.vertcat(upper, -lfv - gamma)
    outs = [phi, lf, lg, lower, a_in, upper]
    scatter = getattr(filt, "_scatter", None)
    if scatter is not None:
        terms = [ca.if_else(mask[j] > 0, scatter(x, o[:, j]), 0) for j in range(slots)]
        outs.append(ca.SX(sum(terms[1:], terms[0])))
    if filt.cost is not None:  # its reference control, -H^-1 F(x)
        outs.append(filt.cost.function(x))
    if nc:
        outs.append(ca.vertcat(v, gamma))
    return ca.Function("sf_problem", [x, o, mask], [ca.densify(e) for e in outs])


def _decay_define(filt: SafetyFilter, slots: int) -> tuple[str, str]:
    """``SF_DECAY_OF(j)``, the decay of row j: one constant, or a table of every row's."""
    if filt.decay is not None:  # SF_DECAY too, for drivers of earlier versions (benchmarks)
        return f"#define SF_DECAY {filt.decay!r}\n#define SF_DECAY_OF(j) (SF_DECAY)", ""
    table = _c_array(filt.row_decays(slots))
    return "#define SF_DECAY_OF(j) (sf_decay[j])", f"static const double sf_decay[] = {table};\n"


def _c_array(values: NDArray[np.float64]) -> str:
    """A C initializer of doubles; an unbounded control's bound is INFINITY."""

    def one(v: float) -> str:
        return repr(v) if np.isfinite(v) else ("INFINITY" if v > 0 else "(-INFINITY)")

    return "{" + ", ".join(one(float(v)) for v in values) + "}"


def generate(filt: SafetyFilter, slots: int, conflicts: bool = True) -> tuple[str, str]:
    """The complete C source of the compiled filter and the fingerprint it reports.

    The source is the configuration, the CasADi code and the driver; the fingerprint
    names the slots and sizes it was built for and the hash of everything else, and is
    compiled into the library (``sf_fingerprint()``), so a library is used only for the
    build it was made for.
    """
    fn = _problem_function(filt, slots)
    cg = ca.CodeGenerator("sf_problem", {"with_header": False, "casadi_real": "double"})
    cg.add(fn)
    system = filt.system
    nc = len(filt.clfs)
    wide = np.full(nc, np.inf)
    config = {
        "SF_N": system.n_x,
        "SF_NO": filt.n_obstacle,
        "SF_MU": system.n_u,
        "SF_NC": nc,
        "SF_M": system.n_u + nc,
        "SF_COST": int(filt.cost is not None),
        "SF_K": slots,
        "SF_P": len(filt.obstacle_indices),
        "SF_S": filt.rows.state_rows,
        "SF_R": system.n_input_constraints + nc,
        "SF_SELECT_ALL": int(filt.constrain_all),
        "SF_ADAPTED": int(hasattr(filt, "_scatter")),
        "SF_MIN_EIG": repr(getattr(filt, "min_eigenvalue", 1.0)),
        "SF_UMIN": _c_array(np.concatenate([system.u_min, -wide])),
        "SF_UMAX": _c_array(np.concatenate([system.u_max, wide])),
        "SF_SSCALE": _c_array(np.concatenate([filt._s_scale, [1.0]])),
        **_metric_defines(filt),
        "SF_PROBLEM": "sf_problem",
        "SF_SZ_ARG": max(fn.sz_arg(), 3),
        "SF_SZ_RES": max(fn.sz_res(), 9),
        "SF_CONFLICT": int(conflicts),
        "SF_SZ_IW": fn.sz_iw(),
        "SF_SZ_W": fn.sz_w(),
    }
    decay_define, decay_table = _decay_define(filt, slots)
    defines = "\n".join([*(f"#define {k} {v}" for k, v in config.items()), decay_define])
    csrc = resources.files("safefilter").joinpath("csrc")
    driver = csrc.joinpath("sf_filter.c").read_text()
    python = csrc.joinpath("sf_python.c").read_text()
    body = (
        f"/* generated by safefilter {type(filt).__name__} with CasADi {CASADI_VERSION} */\n"
        f"{defines}\n{decay_table}{cg.dump()}\n{driver}\n#ifdef SF_PYTHON\n{python}#endif\n"
    )
    keys = ("SF_N", "SF_NO", "SF_M", "SF_K", "SF_P", "SF_S", "SF_R", "SF_ADAPTED", "SF_NC",
            "SF_COST", "SF_CONFLICT")  # fmt: skip
    shape = {k: config[k] for k in keys}
    fp = build_fingerprint("safefilter-filter/3", shape, body)
    module = _module_name(fp)
    head = (
        "#ifdef SF_PYTHON\n#define _POSIX_C_SOURCE 200809L /* as Python.h, before any header */\n"
        "#endif\n"
        f'#define SF_FINGERPRINT "{fp}"\n#define SF_MODULE_NAME "{module}"\n'
        f"#define SF_PYINIT PyInit_{module}\n"
    )
    return head + body, fp


def _metric_defines(filt: SafetyFilter) -> dict[str, object]:
    """A cost's constant metric ``diag(H / h, I)`` and its Cholesky factor, for the C QP
    (``SF_METRIC``); none where the metric is the identity or the adapted one."""
    if filt.cost is None or np.array_equal(filt.cost.H / filt.cost.scale, np.eye(filt.system.n_u)):
        return {"SF_METRIC": 0}
    m, nc = filt.system.n_u, len(filt.clfs)
    q = np.eye(m + nc)
    q[:m, :m] = filt.cost.H / filt.cost.scale
    chol = np.asarray(np.linalg.cholesky(q), dtype=float)
    return {"SF_METRIC": 1, "SF_Q": _c_array(q.reshape(-1)), "SF_CHOL": _c_array(chol.reshape(-1))}


def _module_name(fingerprint: str) -> str:
    """The CPython module a library of this build defines (PyInit_<name>)."""
    return "sf_" + fingerprint.rsplit("src=", 1)[1][:24]


def generate_source(filt: SafetyFilter, slots: int, conflicts: bool = True) -> str:
    """The complete C source of the compiled filter (see :func:`generate`)."""
    return generate(filt, slots, conflicts)[0]


@dataclass(frozen=True)
class BatchResult:
    """Results of N problems. ``status_code`` 0/1/2 index :data:`STATUSES`."""

    u: NDArray[np.float64]
    status_code: NDArray[np.int32]
    slack: NDArray[np.float64]
    phi: NDArray[np.float64]
    active: NDArray[np.bool_]
    solve_time: float
    steps: NDArray[np.int32]
    """Solver steps per problem (Goldfarb-Idnani's and the phase-one LP's; 0 for a
    passthrough), for tests and profiling: the cost of a call is about linear in them."""
    clf: NDArray[np.float64] | None = None
    """With CLFs, (N, 3, CLFs): per problem V, gamma(V) and delta of each CLF (see
    :attr:`FilterResult.clf`); also as ``clf_value``, ``clf_rate``, ``clf_relaxation``."""

    conflicts: NDArray[np.float64] | None = field(default=None, repr=False)
    """The C code's conflict rows of every problem (decoded by :meth:`conflict`)."""
    rows: RowLayout | None = field(default=None, repr=False)
    slots: int = 0

    def conflict(self, i: int) -> Conflict | None:
        """Problem ``i``'s conflict where it is infeasible (see :attr:`FilterResult.conflict`;
        an obstacle is named by its slot); None otherwise."""
        if self.conflicts is None or self.rows is None or self.status_code[i] != 2:
            return None
        n = int(self.conflicts[i, 0])
        if n == 0:
            return None
        width = 3 + self.u.shape[1]
        table = self.conflicts[i, 1 : 1 + n * width].reshape(n, width)
        return self.rows.decode_conflict((table, self.slots))

    def conflict_obstacles(self) -> NDArray[np.int64]:
        """Per problem: how many obstacle rows its conflict holds, -1 where it is not
        infeasible (read off the C code's rows, without naming them)."""
        out = np.full(self.u.shape[0], -1, dtype=np.int64)
        if self.conflicts is None or self.rows is None:
            return out
        width, head = 3 + self.u.shape[1], len(self.rows.obstacle_indices) * self.slots
        for i in np.flatnonzero(self.status_code == 2):
            n = int(self.conflicts[i, 0])
            ids = self.conflicts[i, 1 : 1 + n * width : width]
            out[i] = int(np.sum(ids < head))
        return out

    @property
    def clf_value(self) -> NDArray[np.float64] | None:
        return None if self.clf is None else self.clf[:, 0]

    @property
    def clf_rate(self) -> NDArray[np.float64] | None:
        return None if self.clf is None else self.clf[:, 1]

    @property
    def clf_relaxation(self) -> NDArray[np.float64] | None:
        return None if self.clf is None else self.clf[:, 2]

    @property
    def status(self) -> NDArray[np.str_]:
        """The status of each problem as a string."""
        return np.array(STATUSES)[self.status_code]

    @property
    def safety_intervened(self) -> NDArray[np.bool_]:
        """Per problem: u_ref changed while some obstacle was constrained (see
        :attr:`FilterResult.safety_intervened`)."""
        return (self.status_code != 0) & self.active.any(axis=1)


_P = ctypes.c_void_p


class CompiledFilter:
    """A filter running as C: same call, same :class:`FilterResult`; plus :meth:`batch`.

    Safe to share between threads (see the module docstring) and to pickle or deep-copy:
    a copy re-attaches to the cached library (rebuilding it where it is missing).
    """

    def __init__(
        self,
        filt: SafetyFilter,
        max_obstacles: int,
        path: Path,
        cache_hit: bool,
        fingerprint: str,
        cache_dir: Path | None = None,
        extension: bool = False,
    ):
        self.filter = filt
        self.max_obstacles = max_obstacles
        self.library_path = path
        self.cache_hit = cache_hit
        self.fingerprint = fingerprint
        self._cache_dir = cache_dir
        self._lib = open_library(path, "sf_fingerprint", fingerprint)
        self._lib.sf_call.argtypes = [_P, ctypes.c_int]
        self._lib.sf_call.restype = ctypes.c_int
        self._lib.sf_batch.argtypes = [ctypes.c_int] + [_P] * 13
        self._lib.sf_batch.restype = ctypes.c_int
        n, n_o, m, k = filt.system.n_x, filt.n_obstacle, filt.system.n_u, max_obstacles
        self._n, self._n_o, self._m = n, n_o, m
        self._shapes = ((n,), (m,), (n_o,))
        self._p, self._s = len(filt.obstacle_indices), filt.rows.state_rows
        self._rows = self._p * k + self._s  # rows of phi and active in the C buffers
        self._layout = filt.rows
        self._nc, self._cost = len(filt.clfs), filt.cost is not None
        self._x, self._o, self._uref = np.zeros(n), np.zeros((k, n_o)), np.zeros(m)
        self._u, self._slack, self._phi = np.zeros(m + self._nc), np.zeros(1), np.zeros(self._rows)
        self._active, self._bad = np.zeros(self._rows, np.bool_), np.zeros(1, np.int32)
        self._steps, self._clf = np.zeros(1, np.int32), np.zeros(3 * self._nc + 1)
        self._conf_width = 3 + m
        self._conf = np.zeros(1 + (m + self._nc + 1) * self._conf_width)  # SF_CONF_SIZE
        self._buffers = (
            self._x,
            self._o,
            self._uref,
            self._u,
            self._slack,
            self._phi,
            self._active,
            self._bad,
            self._steps,
            self._clf,
            self._conf,
        )  # kept alive: the context holds their addresses
        self._ctx = (_P * len(self._buffers))(*(a.ctypes.data for a in self._buffers))
        self._ctx_address = ctypes.addressof(self._ctx)
        self._call = self._lib.sf_call
        self._lock = threading.Lock()
        module = _load_extension(path, fingerprint) if extension else None
        self._solve = None if module is None else module.solve
        self._control = None if module is None else module.control
        self.conflicts = True
        """Whether an infeasible result names its conflict (``compile(conflicts=...)``)."""

    def __reduce__(self) -> tuple:
        """Pickle by what defines it; the copy re-attaches to (or rebuilds) the library."""
        return (_reattach, (self.filter, self.max_obstacles, self._cache_dir, self.conflicts))

    def _raise(self, code: int, bad: int, x: NDArray, obstacles: NDArray, u_ref: NDArray) -> None:
        if code == -1:
            self.filter.check_inputs(x, obstacles, u_ref)  # raises, naming the value
            raise NonFiniteInputError("an input holds NaN or inf; pass finite numbers.")
        if code == -2:
            slots = np.zeros((self.max_obstacles, self._n_o))
            slots[: obstacles.shape[0]] = obstacles
            phi, lf, lg = self._all_rows(x, slots)
            self.filter._raise_undefined(bad, x, slots, phi, lf, lg, slots=self.max_obstacles)
        if code == -3:
            raise EmptyControlSetError(
                f"no control satisfies the control bounds and the input constraints at "
                f"x={x.tolist()}; the state is outside what the system allows."
            )
        raise SolverError(
            f"the compiled QP failed (code {code}) at x={x.tolist()}; please report it."
        )

    def _all_rows(
        self, x: NDArray[np.float64], slots: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """phi, L_f, L_g of every row of the C buffers (every slot), in NumPy, for messages."""
        with np.errstate(all="ignore"):
            parts: list[Any] = [idx.evaluate(x, slots) for idx in self.filter.obstacle_indices]
            parts += [sidx.evaluate(x) for sidx in self.filter.state_indices]
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))  # type: ignore[return-value]

    def _used(self, buf: NDArray, k: int) -> NDArray:
        """The rows of a C buffer in use with k obstacles, compacted (a copy)."""
        if self._p == 1 and self._s == 0:
            return buf[:k].copy()
        slots = self.max_obstacles
        parts = [buf[p * slots : p * slots + k] for p in range(self._p)]
        return np.concatenate([*parts, buf[self._p * slots :]])

    def __call__(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None
    ) -> FilterResult:
        """Same contract as the uncompiled filter, for up to ``max_obstacles`` obstacles."""
        if self._solve is not None:
            res = self._solve(x, obstacles, u_ref, self._layout)
            if res is not None:
                return res  # type: ignore[no-any-return]
        return self._call_ctypes(x, obstacles, u_ref)

    def control(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None
    ) -> tuple[NDArray[np.float64], int]:
        """The control and its status code alone (0 passthrough, 1 projected, 2
        infeasible: an index of :data:`STATUSES`), without building the
        :class:`FilterResult`: for control loops that need no more. The same ``u`` as the
        call, and the same errors."""
        if self._control is not None:
            out = self._control(x, obstacles, u_ref)
            if out is not None:
                return out  # type: ignore[no-any-return]
        res = self(x, obstacles, u_ref)
        return res.u, STATUSES.index(res.status)

    def conflict(self, x: ArrayLike, obstacles: ArrayLike | None) -> Conflict | None:
        """Why no safe control exists at ``x``: the filter's own
        :meth:`~safefilter.filters.base.SafetyFilter.conflict` (computed in Python, for
        the rows this compiled filter imposes: the same rows). An infeasible result of
        the compiled call carries its own (:attr:`FilterResult.conflict`)."""
        return self.filter.conflict(x, obstacles)

    def _call_ctypes(
        self, x: ArrayLike, obstacles: ArrayLike | None, u_ref: ArrayLike | None
    ) -> FilterResult:
        """The call through ctypes: every input form, every error, the far field."""
        start = time.perf_counter()
        self.filter._check_reference(u_ref)
        given = u_ref
        if u_ref is None:  # a cost's filter: its reference is computed in C
            u_ref = self._uref
        if type(x) is not np.ndarray or x.dtype is not _F64:
            x = real(x, "x")
        if obstacles is None or self._p == 0:
            x, obstacles, u_ref = self.filter.check_inputs(x, obstacles, u_ref)  # type: ignore[assignment]
        assert obstacles is not None
        if type(obstacles) is not np.ndarray or obstacles.dtype is not _F64:
            obstacles = real(obstacles, "obstacles")
        if type(u_ref) is not np.ndarray or u_ref.dtype is not _F64:
            u_ref = real(u_ref, "u_ref")  # type: ignore[arg-type]
        if (x.shape, u_ref.shape, obstacles.shape[1:]) != self._shapes or obstacles.ndim != 2:
            x, obstacles, u_ref = self.filter.check_inputs(x, obstacles, u_ref)  # type: ignore[assignment]
        k = obstacles.shape[0]
        if k > self.max_obstacles:
            raise InputShapeError(
                f"{k} obstacles passed but the filter was compiled for max_obstacles="
                f"{self.max_obstacles}; compile with a larger max_obstacles or pass the "
                f"{self.max_obstacles} nearest."
            )
        with self._lock:
            self._x[:] = x
            self._uref[:] = u_ref
            self._o[:k] = obstacles
            code = self._call(self._ctx_address, k)
            if code == SF_FAR:
                return self.filter.filter(x, obstacles, given)
            if code < 0:
                self._raise(code, int(self._bad[0]), x, obstacles, given)  # type: ignore[arg-type]
            n_conf = int(self._conf[0])
            conflict = None
            if n_conf:
                table = self._conf[1 : 1 + n_conf * self._conf_width].reshape(n_conf, -1)
                conflict = (table.copy(), self.max_obstacles)
            return FilterResult._from_fresh(
                self._u[: self._m].copy(),
                STATUSES[code],
                float(self._slack[0]),
                self._used(self._phi, k),
                self._used(self._active, k),
                time.perf_counter() - start,
                self._layout,
                self._clf_rows(self._clf),
                conflict,
            )

    def _clf_rows(self, buf: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """The C buffer's V, gamma(V) and delta per CLF as (..., 3, CLFs) (a copy); None
        without CLFs."""
        if not self._nc:
            return None
        return buf[..., : 3 * self._nc].reshape(*buf.shape[:-1], 3, self._nc).copy()

    def batch(
        self,
        x: ArrayLike,
        obstacles: ArrayLike | None,
        mask: ArrayLike | None,
        u_ref: ArrayLike | None,
    ) -> BatchResult:
        """Solve N problems in one C call.

        Args:
            x: (N, n) states. obstacles: (N, M, n_o) with M = max_obstacles.
            mask: (N, M), nonzero where a slot holds an obstacle (others are ignored).
            u_ref: (N, m) reference controls; None for a filter with a cost.
        obstacles and mask are None for a filter without per-obstacle indices (the only
        value it takes; a filter with them refuses None: a mask of zeros means none).
        ``phi`` and ``active`` of the result have one column per row of the C buffers:
        index p's slot j at ``p * M + j``, then the state rows.
        """
        start = time.perf_counter()
        m, k = self._m, self.max_obstacles
        xa = np.ascontiguousarray(real(x, "x"))
        n_prob = xa.shape[0] if xa.ndim == 2 else -1
        if (obstacles is None) != (mask is None):
            raise InputShapeError(
                "batch: pass obstacles and mask both, or both as None (no obstacles)."
            )
        if obstacles is None and self._p > 0:
            raise InputShapeError(
                "batch: obstacles is None, but this filter has a per-obstacle index: None "
                "would drop its rows without a word. Pass obstacles (N, max_obstacles, n_o) "
                "with a mask, all zero for none."
            )
        if obstacles is None:
            obstacles, mask = (
                np.zeros((max(n_prob, 0), k, self._n_o)),
                np.zeros((max(n_prob, 0), k)),
            )
        elif self._p == 0:
            raise InputShapeError(
                "batch: this filter has no per-obstacle index, so it takes no obstacles; pass "
                "obstacles=None and mask=None."
            )
        oa = np.ascontiguousarray(real(obstacles, "obstacles"))
        ma = np.ascontiguousarray(real(mask, "mask"))  # type: ignore[arg-type]
        self.filter._check_reference(u_ref)
        if u_ref is None:
            u_ref = np.zeros((max(n_prob, 0), m))
        ua = np.ascontiguousarray(real(u_ref, "u_ref"))
        expected = {
            "x": ((n_prob, self._n), xa),
            "obstacles": ((n_prob, k, self._n_o), oa),
            "mask": ((n_prob, k), ma),
            "u_ref": ((n_prob, m), ua),
        }
        for name, (shape, arr) in expected.items():
            if n_prob < 0 or arr.shape != shape:
                raise InputShapeError(
                    f"batch: {name} must have shape {tuple('N' if s == -1 else s for s in shape)}"
                    f" (N problems, max_obstacles={k}); got {arr.shape}."
                )
        u, slack = np.empty((n_prob, m + self._nc)), np.empty(n_prob)
        phi, active = np.empty((n_prob, self._rows)), np.empty((n_prob, self._rows), np.bool_)
        status, bad = np.empty(n_prob, np.int32), np.empty(n_prob, np.int32)
        steps, clf = np.zeros(n_prob, np.int32), np.empty((n_prob, 3 * self._nc + 1))
        conf = np.empty((n_prob, self._conf.size))  # the C code writes what is read
        buffers = (xa, oa, ma, ua, u, slack, phi, active, status, bad, steps, clf, conf)
        first = self._lib.sf_batch(n_prob, *(a.ctypes.data for a in buffers))
        if first >= 0:
            code = int(status[first])
            if code == -1:
                raise NonFiniteInputError(
                    f"batch problem {first}: "
                    f"{_non_finite(xa[first], oa[first], ma[first], ua[first])}; pass finite "
                    "numbers."
                )
            try:
                self._raise(code, int(bad[first]), xa[first], oa[first], ua[first])
            except (UndefinedIndexError, EmptyControlSetError, SolverError) as exc:
                raise type(exc)(f"batch problem {first}: {exc}") from None
        for i in np.flatnonzero(status == SF_FAR):  # u_ref far outside the box: exact path
            try:
                one = self.filter.filter(xa[i], oa[i][ma[i] != 0], None if self._cost else ua[i])
            except (EmptyControlSetError, SolverError) as exc:
                raise type(exc)(f"batch problem {i}: {exc}") from None
            u[i, :m], slack[i], status[i] = one.u, one.slack, STATUSES.index(one.status)
        return BatchResult(
            u[:, :m], status, slack, phi, active, time.perf_counter() - start, steps,
            self._clf_rows(clf), conf, self._layout, k,
        )  # fmt: skip


def _non_finite(x: NDArray, obstacles: NDArray, mask: NDArray, u_ref: NDArray) -> str:
    """Which array of one batch problem holds a NaN or an inf, and where."""
    for name, arr in (("x", x), ("u_ref", u_ref)):
        bad = np.argwhere(~np.isfinite(arr))
        if len(bad):
            return f"{name}[{int(bad[0][0])}] is {arr[tuple(bad[0])]}"
    live = np.flatnonzero(mask != 0)
    for j in live:
        bad = np.argwhere(~np.isfinite(obstacles[j]))
        if len(bad):
            value = obstacles[j][tuple(bad[0])]
            return f"obstacles[{j}, {int(bad[0][0])}] (slot {j}, unmasked) is {value}"
    return "NaN or inf in x, u_ref or an unmasked obstacle"


_F64 = np.dtype(np.float64)


def _load_extension(path: Path, fingerprint: str):  # type: ignore[no-untyped-def]
    """The library's CPython module, ``solve`` and ``control`` (checked by its fingerprint)."""
    name = _module_name(fingerprint)
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_loader(name, loader)
    if spec is None:  # pragma: no cover - spec_from_loader always returns a spec here
        raise CodegenError(f"cannot load {path} as a Python extension")
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    module.setup(FilterResult, *STATUSES)
    return module


def real(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """``value`` as a float array; complex, string or object input is refused."""
    from .filters.base import as_real

    return as_real(name, value)


def _reattach(
    filt: SafetyFilter, max_obstacles: int, cache_dir: Path | None, conflicts: bool = True
) -> CompiledFilter:
    return compile_filter(filt, max_obstacles, cache_dir=cache_dir, conflicts=conflicts)


# The methods whose behaviour the generated C reproduces; a subclass or an instance that
# replaces one compiles to a different filter, so compile() refuses it.
_GENERATED = ("filter", "__call__", "check_inputs", "_constraints", "evaluate_index", "_select")


def _check_compilable(filt: SafetyFilter) -> None:
    from .filters.base import SafetyFilter
    from .filters.ssa import AdaptedSSA

    cls = type(filt)
    known = {name: getattr(SafetyFilter, name) for name in _GENERATED}
    known_metric: list[object] = [SafetyFilter.metric]
    if isinstance(filt, AdaptedSSA) and hasattr(filt, "_scatter"):
        known_metric = [AdaptedSSA.metric]
    bad = [name for name, fn in known.items() if getattr(cls, name) is not fn]
    if cls.metric not in known_metric:
        bad.append("metric")
    bad += [name for name in (*_GENERATED, "metric") if name in vars(filt)]
    if bad:
        raise CodegenError(
            f"{cls.__name__} overrides {', '.join(sorted(set(bad)))}, which the generated C "
            "does not reproduce: compiling it would give a different filter. Use it "
            "uncompiled, or express the change as data the generator reads "
            "(constrain_all, decay, the index, the AdaptedSSA options)."
        )


def compile_filter(
    filt: SafetyFilter,
    max_obstacles: int = 8,
    *,
    cache_dir: str | Path | None = None,
    conflicts: bool = True,
) -> CompiledFilter:
    """Generate, compile (or load from the cache) and wrap ``filt``. ``conflicts``: an
    infeasible result names its conflicting rows (:attr:`FilterResult.conflict`); False
    builds without (for measuring what that costs).

    Raises:
        CodegenError: ``max_obstacles`` is not a positive integer, the filter's decision
            rule is not one the generator reproduces, or the cache or compiler failed.
    """
    if (
        isinstance(max_obstacles, (bool, np.bool_))
        or not isinstance(max_obstacles, numbers.Integral)
        or max_obstacles < 1
    ):
        raise CodegenError(
            f"max_obstacles must be a positive integer (the number of obstacle slots); got "
            f"{max_obstacles!r}."
        )
    max_obstacles = int(max_obstacles)
    if max_obstacles > MAX_SLOTS:
        raise CodegenError(
            f"max_obstacles={max_obstacles} exceeds {MAX_SLOTS}: the generated code grows "
            "with the slots and each call keeps its rows on the caller's stack. Pass the "
            f"{MAX_SLOTS} nearest obstacles, or use the uncompiled filter."
        )
    _check_compilable(filt)
    source, fp = generate(filt, max_obstacles, conflicts)
    cache = None if cache_dir is None else Path(cache_dir)
    path, hit, extension = build_filter_library(source, cache)
    out = CompiledFilter(filt, max_obstacles, path, hit, fp, cache, extension=extension)
    out.conflicts = conflicts
    return out


def build_filter_library(source: str, cache_dir: Path | None = None) -> tuple[Path, bool, bool]:
    """Build (or find in the cache) a filter's library as ``compile`` does: a CPython
    extension too where :func:`extension_flags` allows, else for ctypes alone.

    Returns ``(path, cache_hit, is_extension)``.
    """
    flags = extension_flags()
    if flags:
        try:
            path, hit = build_library(source, cache_dir, FILTER_CFLAGS + flags)
            return path, hit, True
        except CompileFailedError as exc:  # e.g. headers that do not compile: ctypes alone
            log.warning("building the CPython call failed; using ctypes: %s", exc)
    path, hit = build_library(source, cache_dir, FILTER_CFLAGS)
    return path, hit, False


def extension_flags() -> tuple[str, ...]:
    """Compiler flags that build the library as a CPython extension too (the fast single
    call), or () where Python's or NumPy's headers are missing (ctypes alone then).

    The flags name the interpreter's and NumPy's versions, so the compile cache keeps
    one library per interpreter and NumPy.
    """
    if os.environ.get("SAFEFILTER_NO_EXTENSION"):
        return ()
    include = sysconfig.get_paths().get("include")
    np_include = np.get_include()
    if not include or not os.path.exists(os.path.join(include, "Python.h")):
        return ()
    if not os.path.exists(os.path.join(np_include, "numpy", "arrayobject.h")):
        return ()
    abi = f"{sys.implementation.cache_tag}-numpy{np.__version__}"
    return ("-DSF_PYTHON=1", f"-DSF_ABI={abi.replace('.', '_').replace('-', '_')}",
            f"-I{include}", f"-I{np_include}")  # fmt: skip
