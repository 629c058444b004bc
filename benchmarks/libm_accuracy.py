"""How far the transcendental functions that ``verify.interval`` calls are from exact.

The interval bounds widen each transcendental result by ``TRANSCENDENTAL_ULPS`` ulps
(4), which is sound only if NumPy's functions and the C library's (the compiled
evaluator's) are that close to the exact values. This measures both, on arguments spread
over each function's domain (log-uniform magnitudes, both signs), against mpmath at 40
digits: the largest error in ulps of the exactly rounded value.

Run: python benchmarks/libm_accuracy.py [--n 10000]
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import math

import mpmath
import numpy as np

from verify.interval_ops import _MONOTONE, TRANSCENDENTAL_ULPS, TRIG_EXACT_BELOW

mpmath.mp.dps = 40


def _magnitudes(rng: np.random.Generator, n: int, low: float, high: float) -> np.ndarray:
    return 10.0 ** rng.uniform(low, high, n)


def _signed(rng: np.random.Generator, n: int, low: float, high: float) -> np.ndarray:
    return rng.choice([-1.0, 1.0], n) * _magnitudes(rng, n, low, high)


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    """Within [-1, 1], many close to the ends."""
    near = rng.choice([-1.0, 1.0], n) * (1.0 - _magnitudes(rng, n, -16, 0))
    return np.where(rng.random(n) < 0.5, near, rng.uniform(-1, 1, n))


def _wide(low: float, high: float):  # type: ignore[no-untyped-def]
    """Both signs, magnitudes 10^low to 10^high."""
    return lambda r, n: _signed(r, n, low, high)


TRIG = math.log10(TRIG_EXACT_BELOW)  # beyond it the interval code uses [-1, 1]
UNARY = {  # name: (NumPy's, the C library's name, mpmath's, arguments)
    "exp": (np.exp, "exp", mpmath.exp, _wide(-8, 2.85)),
    "log": (np.log, "log", mpmath.log, lambda r, n: _magnitudes(r, n, -300, 300)),
    "sin": (np.sin, "sin", mpmath.sin, _wide(-8, TRIG)),
    "cos": (np.cos, "cos", mpmath.cos, _wide(-8, TRIG)),
    "tan": (np.tan, "tan", mpmath.tan, _wide(-8, TRIG)),
    "tanh": (np.tanh, "tanh", mpmath.tanh, _wide(-8, 1.3)),
    "atan": (np.arctan, "atan", mpmath.atan, _wide(-8, 8)),
    "asin": (np.arcsin, "asin", mpmath.asin, _unit),
    "acos": (np.arccos, "acos", mpmath.acos, _unit),
    "sinh": (np.sinh, "sinh", mpmath.sinh, _wide(-8, 2.85)),
    "cosh": (np.cosh, "cosh", mpmath.cosh, _wide(-8, 2.85)),
    "expm1": (np.expm1, "expm1", mpmath.expm1, _wide(-8, 2.85)),
    "log1p": (np.log1p, "log1p", mpmath.log1p, lambda r, n: np.where(
        r.random(n) < 0.5, -1.0 + _magnitudes(r, n, -15, 0.3), _magnitudes(r, n, -8, 8))),
    "asinh": (np.arcsinh, "asinh", mpmath.asinh, _wide(-8, 8)),
    "acosh": (np.arccosh, "acosh", mpmath.acosh, lambda r, n: 1.0 + _magnitudes(r, n, -12, 8)),
    "atanh": (np.arctanh, "atanh", mpmath.atanh, lambda r, n: _unit(r, n) * (1 - 1e-16)),
    "erf": (_MONOTONE["OP_ERF"][0], "erf", mpmath.erf, _wide(-8, 0.8)),
}  # fmt: skip
EXPONENTS = [0.5, 1.5, -0.5, 3.0, -2.0, 2.7]  # constant powers
BINARY = {
    "pow": (np.power, "pow", mpmath.power,
            lambda r, n: (_magnitudes(r, n, -8, 8), r.choice(EXPONENTS, n))),
    "hypot": (np.hypot, "hypot", mpmath.hypot,
              lambda r, n: (_wide(-8, 8)(r, n), _wide(-8, 8)(r, n))),
    "atan2": (np.arctan2, "atan2", mpmath.atan2,
              lambda r, n: (_wide(-8, 8)(r, n), _wide(-8, 8)(r, n))),
}  # fmt: skip


def _ulps(got: float, exact: mpmath.mpf) -> float:
    e = float(exact)
    if e == 0.0 or not math.isfinite(e) or not math.isfinite(got):
        return 0.0 if got == e else math.inf
    return float(abs(mpmath.mpf(got) - exact) / mpmath.mpf(math.ulp(e)))


def main(n: int = 10_000, seed: int = 0) -> list[tuple[str, float, float]]:
    libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
    rng = np.random.default_rng(seed)
    rows = []
    for name, (np_fn, c_name, mp_fn, args) in {**UNARY, **BINARY}.items():
        c_fn = getattr(libm, c_name)
        c_fn.restype = ctypes.c_double
        x = args(rng, n)
        x = x if isinstance(x, tuple) else (x,)
        c_fn.argtypes = [ctypes.c_double] * len(x)
        with np.errstate(all="ignore"):
            got_np = np_fn(*x)
        worst_np = worst_c = 0.0
        for i in range(n):
            point = tuple(float(v[i]) for v in x)
            exact = mp_fn(*(mpmath.mpf(p) for p in point))
            if not isinstance(exact, mpmath.mpf) or not mpmath.isfinite(exact):
                continue
            worst_np = max(worst_np, _ulps(float(got_np[i]), exact))
            worst_c = max(worst_c, _ulps(c_fn(*point), exact))
        rows.append((name, worst_np, worst_c))
    print(f"Largest error in ulps, {n:,} arguments each (the widening: {TRANSCENDENTAL_ULPS})\n")
    print("| function | NumPy | C library |\n| --- | ---: | ---: |")
    for name, a, b in rows:
        print(f"| {name} | {a:.2f} | {b:.2f} |")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=10_000, help="arguments per function")
    main(parser.parse_args().n)
