"""The interval evaluation of :mod:`verify.interval`, compiled to C.

The same instruction list, the same operations (``csrc/interval.c`` mirrors ``_apply``
line by line) and the same outward widening by whole ulps, so the compiled function
encloses every value the NumPy one encloses (the same bits where the operations are
correctly rounded; the C library's transcendental functions and NumPy's differ by an ulp
here and there, inside the widening); it runs the whole program per box in registers
instead of one NumPy pass per instruction, about ten times faster. It also evaluates the
function at points (the centres ``certify`` tests for counterexamples), without going
through CasADi's virtual machine. Libraries are built and cached by
:mod:`safefilter.cache` (same checks: private directory, checksums, a build fingerprint).
"""

from __future__ import annotations

import ctypes
from importlib import resources

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from safefilter.cache import build_library, fingerprint, open_library

from .interval import IntervalFunction

Array = NDArray[np.float64]
CFLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math", "-shared", "-fPIC", "-std=c99")
"""No fused multiply-add: every rounded result must be the one the widening accounts for."""

_P = ctypes.POINTER(ctypes.c_double)


def c_double(value: float | None) -> str:
    """A double as a C literal: repr, or INFINITY, -INFINITY, NAN (repr's inf is not C)."""
    v = float(value)  # type: ignore[arg-type]
    if v != v:
        return "NAN"
    if v in (float("inf"), float("-inf")):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    return repr(v)


def _interval_line(name: str, ins: list[int], o: int, exponent: float | None = None) -> str:
    """C for one instruction on the bound registers ``wl``/``wh`` (output computed into
    temporaries first: CasADi reuses registers, an output may be an input)."""
    a = f"wl[{ins[0]}], wh[{ins[0]}]" if ins and ins[0] >= 0 else ""
    y = f"wl[{ins[1]}], wh[{ins[1]}]" if len(ins) > 1 and ins[1] >= 0 else ""
    if len(ins) > 1 and ins[1] >= 0:
        c, d = f"wl[{ins[1]}]", f"wh[{ins[1]}]"
    l0, h0 = (f"wl[{ins[0]}]", f"wh[{ins[0]}]") if ins and ins[0] >= 0 else ("", "")
    power = c_double(exponent) if exponent is not None else "NAN"
    body = {
        "OP_ASSIGN": f"l = {l0}; h = {h0};",
        "OP_PRINTME": f"l = {l0}; h = {h0};",
        "OP_NEG": f"l = -{h0}; h = -{l0};",
        "OP_TWICE": f"l = 2 * {l0}; h = 2 * {h0};",
        "OP_SQ": f"iv_sq({a}, &l, &h);",
        "OP_SQRT": f"iv_sqrt({a}, &l, &h);",
        "OP_FABS": f"iv_fabs({a}, &l, &h);",
        "OP_SIGN": f"l = sgn({l0}); h = sgn({h0});",
        "OP_EXP": f"l = dnk(exp({l0}), IV_TULPS); h = upk(exp({h0}), IV_TULPS);",
        "OP_LOG": f"iv_log({a}, &l, &h);",
        "OP_SIN": f"iv_trig({a}, 1, &l, &h);",
        "OP_COS": f"iv_trig({a}, 0, &l, &h);",
        "OP_INV": f"iv_div(1.0, 1.0, {a}, &l, &h);",
        "OP_TANH": f"iv_monotone({a}, 0, &l, &h);",
        "OP_ATAN": f"iv_monotone({a}, 1, &l, &h);",
        "OP_ASIN": f"iv_monotone({a}, 2, &l, &h);",
        "OP_ACOS": f"iv_monotone({a}, 3, &l, &h);",
        "OP_SINH": f"iv_monotone({a}, 4, &l, &h);",
        "OP_EXPM1": f"iv_monotone({a}, 5, &l, &h);",
        "OP_LOG1P": f"iv_monotone({a}, 6, &l, &h);",
        "OP_ASINH": f"iv_monotone({a}, 7, &l, &h);",
        "OP_ACOSH": f"iv_monotone({a}, 8, &l, &h);",
        "OP_ATANH": f"iv_monotone({a}, 9, &l, &h);",
        "OP_ERF": f"iv_monotone({a}, 10, &l, &h);",
        "OP_FLOOR": f"iv_round({a}, 1, &l, &h);",
        "OP_CEIL": f"iv_round({a}, 0, &l, &h);",
        "OP_COSH": f"iv_cosh({a}, &l, &h);",
        "OP_TAN": f"iv_tan({a}, &l, &h);",
        "OP_NOT": f"iv_not({a}, &l, &h);",
    }
    if y:
        body |= {
            "OP_ADD": f"iv_add({a}, {y}, &l, &h);",
            "OP_SUB": f"iv_sub({a}, {y}, &l, &h);",
            "OP_MUL": f"iv_mul({a}, {y}, &l, &h);",
            "OP_DIV": f"iv_div({a}, {y}, &l, &h);",
            "OP_FMIN": f"l = mn({l0}, {c}); h = mn({h0}, {d});",
            "OP_FMAX": f"l = mx({l0}, {c}); h = mx({h0}, {d});",
            "OP_LT": f"iv_cmp({a}, {y}, 1, &l, &h);",
            "OP_LE": f"iv_cmp({a}, {y}, 0, &l, &h);",
            "OP_IF_ELSE_ZERO": f"iv_if_else_zero({a}, {y}, &l, &h);",
            "OP_CONSTPOW": f"iv_pow({a}, {power}, &l, &h);",  # the exact exponent
            "OP_ATAN2": f"iv_atan2({a}, {y}, &l, &h);",
            "OP_HYPOT": f"iv_hypot({a}, {y}, &l, &h);",
            "OP_COPYSIGN": f"iv_copysign({a}, {y}, &l, &h);",
            "OP_FMOD": f"iv_fmod({a}, {y}, 0, &l, &h);",
            "OP_REMAINDER": f"iv_fmod({a}, {y}, 1, &l, &h);",
            "OP_POW": f"iv_vpow({a}, {y}, &l, &h);",
            "OP_AND": f"iv_logic({a}, {y}, 1, &l, &h);",
            "OP_OR": f"iv_logic({a}, {y}, 0, &l, &h);",
            "OP_EQ": f"iv_eq({a}, {y}, 1, &l, &h);",
            "OP_NE": f"iv_eq({a}, {y}, 0, &l, &h);",
        }
    return f"{{ double l, h; {body[name]} iv_settle(&l, &h); wl[{o}] = l; wh[{o}] = h; }}"


def _point_line(name: str, ins: list[int], o: int) -> str:
    """C for one instruction at a point (CasADi's own semantics)."""
    a = f"w[{ins[0]}]" if ins and ins[0] >= 0 else ""
    b = f"w[{ins[1]}]" if len(ins) > 1 and ins[1] >= 0 else ""
    expr = {
        "OP_ASSIGN": a,
        "OP_PRINTME": a,
        "OP_NEG": f"-{a}",
        "OP_TWICE": f"2 * {a}",
        "OP_SQ": f"{a} * {a}",
        "OP_SQRT": f"sqrt({a})",
        "OP_FABS": f"fabs({a})",
        "OP_SIGN": f"sgn({a})",
        "OP_EXP": f"exp({a})",
        "OP_LOG": f"log({a})",
        "OP_SIN": f"sin({a})",
        "OP_COS": f"cos({a})",
        "OP_INV": f"1.0 / {a}",
        "OP_ADD": f"{a} + {b}",
        "OP_SUB": f"{a} - {b}",
        "OP_MUL": f"{a} * {b}",
        "OP_DIV": f"{a} / {b}",
        "OP_FMIN": f"fmin({a}, {b})",
        "OP_FMAX": f"fmax({a}, {b})",
        "OP_LT": f"({a} < {b}) ? 1.0 : 0.0",
        "OP_LE": f"({a} <= {b}) ? 1.0 : 0.0",
        "OP_IF_ELSE_ZERO": f"({a} != 0) ? {b} : 0.0",
        "OP_CONSTPOW": f"pow({a}, {b})",
        "OP_TANH": f"tanh({a})",
        "OP_ATAN": f"atan({a})",
        "OP_ASIN": f"asin({a})",
        "OP_ACOS": f"acos({a})",
        "OP_TAN": f"tan({a})",
        "OP_ATAN2": f"atan2({a}, {b})",
        "OP_HYPOT": f"hypot({a}, {b})",
        "OP_SINH": f"sinh({a})",
        "OP_COSH": f"cosh({a})",
        "OP_EXPM1": f"expm1({a})",
        "OP_LOG1P": f"log1p({a})",
        "OP_ASINH": f"asinh({a})",
        "OP_ACOSH": f"acosh({a})",
        "OP_ATANH": f"atanh({a})",
        "OP_ERF": f"erf({a})",
        "OP_FLOOR": f"floor({a})",
        "OP_CEIL": f"ceil({a})",
        "OP_COPYSIGN": f"copysign({a}, {b})",
        "OP_FMOD": f"fmod({a}, {b})",
        "OP_REMAINDER": f"remainder({a}, {b})",
        "OP_POW": f"pow({a}, {b})",
        "OP_NOT": f"({a} == 0) ? 1.0 : 0.0",  # C's !: NaN is true, so !NaN is 0
        "OP_AND": f"({a} != 0 && {b} != 0) ? 1.0 : 0.0",
        "OP_OR": f"({a} != 0 || {b} != 0) ? 1.0 : 0.0",
        "OP_EQ": f"({a} == {b}) ? 1.0 : 0.0",
        "OP_NE": f"({a} != {b}) ? 1.0 : 0.0",
    }[name]
    return f"{{ double t = {expr}; w[{o}] = t; }}"


def _lines(ifn: IntervalFunction) -> tuple[list[str], list[str]]:
    """The C statements of the bounds program and of the point program."""
    bounds, points = [], []
    for pos, (name, ins, outs, const) in enumerate(ifn._program):
        if pos in ifn._stashed:  # an if_else half or its guard: keep its operands
            x, y = ins[0], ins[1]
            bounds.append(f"double s{pos}[4] = {{wl[{x}], wh[{x}], wl[{y}], wh[{y}]}};")
        if pos in ifn._joins:  # points: the addition itself, as CasADi computes it
            then, other, guard = ifn._joins[pos]
            join = f"s{then}[0], s{then}[1], s{then}[2], s{then}[3], s{other}[2], s{other}[3]"
            o, (i, j) = outs[0], ins[:2]
            if guard is None:
                bounds.append(f"iv_join({join}, &wl[{o}], &wh[{o}]);")
            else:  # hand-written halves: joined where the comparison's operands are numbers
                bounds.append(
                    f"{{ double l, h; iv_join({join}, &l, &h); if (iv_finite4(s{guard})) "
                    f"{{ wl[{o}] = l; wh[{o}] = h; }} else "
                    f"iv_add(wl[{i}], wh[{i}], wl[{j}], wh[{j}], &wl[{o}], &wh[{o}]); }}"
                )
            points.append(_point_line(name, list(ins), outs[0]))
        elif name == "OP_INPUT":
            col = int(ifn._in_offsets[ins[0]] + ins[1])
            bounds.append(f"wl[{outs[0]}] = lo[{col}]; wh[{outs[0]}] = hi[{col}];")
            points.append(f"w[{outs[0]}] = x[{col}];")
        elif name == "OP_OUTPUT":
            col = int(ifn._out_offsets[outs[0]] + outs[1])
            bounds.append(f"olo[{col}] = wl[{ins[0]}]; ohi[{col}] = wh[{ins[0]}];")
            points.append(f"out[{col}] = w[{ins[0]}];")
        elif name == "OP_CONST":
            assert const is not None
            bounds.append(f"wl[{outs[0]}] = wh[{outs[0]}] = {c_double(const)};")
            points.append(f"w[{outs[0]}] = {c_double(const)};")
        else:
            exponent = float(const) if name == "OP_CONSTPOW" and const is not None else None
            bounds.append(_interval_line(name, list(ins), outs[0], exponent))
            points.append(_point_line(name, list(ins), outs[0]))
    return bounds, points


def _source(ifn: IntervalFunction, gfn: IntervalFunction | None) -> tuple[str, str]:
    size = max(1, int(ifn.fn.sz_w()))
    bounds, points = _lines(ifn)
    grad = ""
    if gfn is not None:
        if gfn.n_in != ifn.n_in or gfn.n_out != 2 * ifn.n_in:
            raise ValueError("the gradient function must give 2 n_in outputs of the same inputs")
        g_bounds = "\n".join("    " + line for line in _lines(gfn)[0])
        grad = f"""
static inline void iv_grad(const double *lo, const double *hi, double *olo, double *ohi) {{
    double wl[{max(1, int(gfn.fn.sz_w()))}], wh[{max(1, int(gfn.fn.sz_w()))}];
{g_bounds}
}}
"""
    csrc = resources.files("verify").joinpath("csrc")
    bounds_body = "\n".join("    " + line for line in bounds)
    points_body = "\n".join("    " + line for line in points)
    body = f"""{csrc.joinpath("interval.c").read_text()}
#define IV_NIN {ifn.n_in}
#define IV_NOUT {ifn.n_out}
#define IV_MVT {int(gfn is not None)}

static inline void iv_box(const double *lo, const double *hi, double *olo, double *ohi) {{
    double wl[{size}], wh[{size}];
{bounds_body}
}}

static inline void iv_pt(const double *x, double *out) {{
    double w[{size}];
{points_body}
}}
{grad}
{csrc.joinpath("interval_driver.c").read_text()}"""
    n_in, n_out = ifn.n_in, ifn.n_out
    fp = fingerprint(
        "verify-interval/2", {"n_in": n_in, "n_out": n_out, "centred": int(gfn is not None)}, body
    )
    return f'{body}\nconst char *iv_fingerprint(void) {{ return "{fp}"; }}\n', fp


class CompiledIntervalFunction:
    """:class:`~verify.interval.IntervalFunction` in C: ``(lo, hi) -> (lo, hi)`` over
    (B, n_in) boxes, and :meth:`point` for (B, n_in) points.

    Raises :class:`~safefilter.errors.CompilerNotFoundError` without a C compiler and
    :class:`~safefilter.errors.CodegenError` if the cache or the build fails. With
    ``grad_fn`` (the gradients of outputs 0 and 1, :func:`verify.bounds.gradient_function`)
    :meth:`step` tightens those two with the centred form and splits where the bounds of
    phi and the margin are widest (:mod:`verify.bounds`).
    """

    def __init__(self, fn: ca.Function, grad_fn: ca.Function | None = None) -> None:
        self.ifn = IntervalFunction(fn)
        self.gfn = IntervalFunction(grad_fn) if grad_fn is not None else None
        self.n_in, self.n_out = self.ifn.n_in, self.ifn.n_out
        source, fp = _source(self.ifn, self.gfn)
        path, _ = build_library(source, flags=CFLAGS)
        self._lib = open_library(path, "iv_fingerprint", fp)
        for name, n_args in (("iv_eval", 4), ("iv_point", 2)):
            f = getattr(self._lib, name)
            f.restype, f.argtypes = None, [ctypes.c_int64] + [_P] * n_args
        _I = ctypes.POINTER(ctypes.c_int64)
        self._lib.iv_step.restype = ctypes.c_int64
        self._lib.iv_step.argtypes = [ctypes.c_int64, *[_P] * 4, ctypes.c_int64, _P, _I,
                                      *[_P] * 7]  # fmt: skip

    def __call__(self, lo: Array, hi: Array) -> tuple[Array, Array]:
        lo = np.ascontiguousarray(lo, dtype=np.float64)
        hi = np.ascontiguousarray(hi, dtype=np.float64)
        if lo.ndim != 2 or lo.shape[1] != self.n_in or hi.shape != lo.shape:
            raise ValueError(
                f"lo and hi must have shape (B, {self.n_in}); got {lo.shape}, {hi.shape}"
            )
        olo, ohi = np.empty((len(lo), self.n_out)), np.empty((len(lo), self.n_out))
        self._lib.iv_eval(len(lo), _ptr(lo), _ptr(hi), _ptr(olo), _ptr(ohi))
        return olo, ohi

    def point(self, x: Array) -> Array:
        """The function at each row of ``x`` (B, n_in), in double precision."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_in:
            raise ValueError(f"x must have shape (B, {self.n_in}); got {x.shape}")
        out = np.empty((len(x), self.n_out))
        self._lib.iv_point(len(x), _ptr(x), _ptr(out))
        return out

    def step(
        self, lo: Array, hi: Array, scale: Array, free: NDArray[np.bool_], phi_only: bool = False
    ) -> tuple[float, dict[str, NDArray]]:
        """One step of ``certify``'s branch and bound over (B, n_in) boxes, in C: the
        volume of the boxes it decides (in units of ``scale``, the region's sides), and for
        the undecided ones (rows, in order) their
        ``index``, ``lo``/``hi``, ``centre`` and the ``values`` there, ``margin_lo`` and
        the halves' ``left_hi``/``right_lo``. The outputs must be certify's (phi, margin, gap,
        side conditions...). ``phi_only``: split by phi's smear alone (the rule before the
        margin's share counted, kept to measure against)."""
        lo = np.ascontiguousarray(lo, dtype=np.float64)
        hi = np.ascontiguousarray(hi, dtype=np.float64)
        nb, n = lo.shape
        out = {
            "index": np.empty(nb, np.int64),
            **{k: np.empty((nb, n)) for k in ("lo", "hi", "centre", "left_hi", "right_lo")},
            "values": np.empty((nb, self.n_out)),
            "margin_lo": np.empty(nb),
        }
        volume = np.zeros(1)
        sc = np.ascontiguousarray(scale, dtype=np.float64)
        fr = np.ascontiguousarray(free, dtype=np.float64)
        m = self._lib.iv_step(
            nb, _ptr(lo), _ptr(hi), _ptr(sc), _ptr(fr), int(phi_only), _ptr(volume),
            out["index"].ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
            *[_ptr(out[k]) for k in ("lo", "hi", "centre", "values", "margin_lo",
                                     "left_hi", "right_lo")],
        )  # fmt: skip
        return float(volume[0]), {k: v[:m] for k, v in out.items()}


def _ptr(a: NDArray) -> ctypes._Pointer:  # type: ignore[type-arg]
    return a.ctypes.data_as(_P)
