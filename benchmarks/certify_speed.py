"""Proof time of ``verify.certify`` before and after its speed-ups, in the same process.

The claim is the CLI's ``python -m verify certify --v-max 0`` (the paper's index, no
velocity bound, relative velocities up to 0.04 per axis) over distance ranges that make
it harder: the sensing range d_high from 0.12 to 0.25, and the closest distance d_low
down to 0.01, where the 1/d terms of the index's derivatives blow up. Each claim is run
four ways, each adding one change to the one before:

- before: the NumPy interval evaluation, natural form, depth-first search (as it was);
- + C: the same boxes, evaluated by the generated C program (``verify.interval_c``);
- + centred form: phi and the margin also bounded by the mean-value form, boxes split
  where phi changes most (``verify.bounds``);
- + best first: the largest open box first, half of each batch a dive
  (``verify.frontier``);
- + kinks, shares: the margin's gradient through its kinks (a min over controls) and
  the split by each side's share of phi's and the margin's bounds (``verify.bounds``):
  the default.

Then the paper's claims (the command line's defaults: the one-step robot model,
|u| <= 0.04, |v + u| <= 0.02, obstacles up to 0.015 per axis, one eighth of the region
by symmetry), the last two ways only, up to ``--budget`` boxes each: k = 4, and the
boundary claim of k = 1 with eta 0 on both robot models.

A proof's box count does not depend on the search order, so the last two rows differ
only in time; the order matters for "unknown" (how much is decided) and "refuted". The
C library is compiled once per claim before timing (its compile time is shown apart).

Run: python benchmarks/certify_speed.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import casadi as ca

from safefilter import ControlAffineSystem, ObstacleModel, SafetyIndex
from verify.bounds import gradient_function
from verify.certify import certify, margin_function
from verify.interval_c import CompiledIntervalFunction

WAYS = {
    "before": {"compiled": False, "tighten": False, "search": "depth"},
    "+ C": {"compiled": True, "tighten": False, "search": "depth"},
    "+ centred form": {"compiled": True, "tighten": "phi", "search": "depth"},
    "+ best first": {"compiled": True, "tighten": "phi", "search": "best"},
    "+ kinks, shares": {"compiled": True, "tighten": True, "search": "best"},
}
PAPER = {  # the paper's bounds (the command line's defaults): the two last ways only
    "paper, k 4": ["--k", "4"],
    "paper, boundary 1e-3, eta 0": ["--boundary", "1e-3", "--eta", "0"],
    "paper, boundary 1e-3, eta 0, continuous": [
        "--boundary", "1e-3", "--eta", "0", "--robot-model", "continuous",
    ],
}  # fmt: skip


def claim(d_low: float, d_high: float, v: float = 0.04):  # type: ignore[no-untyped-def]
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=None)
    obstacle = ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)
    x, o = system.state, obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    boxes = ([0, 0, -v, -v], [0, 0, v, v]), ([-d_high, -d_high, 0, 0], [d_high, d_high, 0, 0])
    return index, [d - d_low, d_high - d], boxes


def compile_seconds(index, eta, where) -> float:  # type: ignore[no-untyped-def]
    """Time to build both C programs of a claim into an empty cache."""
    fn = margin_function(index, eta, where)
    grad = gradient_function(index, fn)
    old = os.environ.get("SAFEFILTER_CACHE")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["SAFEFILTER_CACHE"] = tmp
        try:
            start = time.perf_counter()
            CompiledIntervalFunction(fn)
            CompiledIntervalFunction(fn, grad)
            return time.perf_counter() - start
        finally:
            if old is None:
                del os.environ["SAFEFILTER_CACHE"]
            else:
                os.environ["SAFEFILTER_CACHE"] = old


def paper_claim(argv: list[str]):  # type: ignore[no-untyped-def]
    """``python -m verify certify ARGV``'s claim: (index, eta, where, (x_box, o_box))."""
    from verify.__main__ import _parser, build_claim

    args = _parser().parse_args(["certify", *argv])
    _, _, index, x_box, o_box, where = build_claim(args)
    return index, args.eta, where, (x_box, o_box)


def main(
    quick: bool = False, paper: bool = True, budget: int = 20_000_000
) -> list[tuple[str, str, str, int, float, float]]:
    cases: list = [
        (f"d in [{lo}, {hi}]", *claim(lo, hi), n, WAYS)
        for lo, hi, n in ((0.03, 0.12, 4_000_000), (0.03, 0.25, 14_000_000),
                          (0.01, 0.18, 5_000_000))
    ]  # fmt: skip
    last = {k: WAYS[k] for k in ("+ best first", "+ kinks, shares")}
    if paper:
        for name, argv in PAPER.items():
            index, eta, where, boxes = paper_claim(argv)
            cases.append((name, index, where, boxes, budget, last, eta))
    if quick:
        cases = [("d in [0.04, 0.06]", *claim(0.04, 0.06), 1_000_000, WAYS)]
    rows = []
    print("| claim | way | verdict | boxes | seconds | speed-up |")
    print("| --- | --- | --- | ---: | ---: | ---: |")
    for name, index, where, (bx, bo), budget_i, ways, *eta_given in cases:
        eta = eta_given[0] if eta_given else 0.5
        for kwargs in ways.values():  # build (or load) the libraries outside the timing
            certify(index, bx, bo, eta, where=where, max_boxes=1, **kwargs)
        base = None
        for way, kwargs in ways.items():
            cert = certify(index, bx, bo, eta, where=where, max_boxes=budget_i, **kwargs)
            base = base or cert.seconds
            verdict = cert.status
            if verdict == "unknown":
                verdict += f" ({100 * cert.proved_fraction:.1f}% decided)"
            rows.append((name, way, verdict, cert.boxes, cert.seconds, base / cert.seconds))
            print(
                f"| {name} | {way} | {verdict} | {cert.boxes:,} | {cert.seconds:.2f} | "
                f"{base / cert.seconds:.1f}x |",
                flush=True,
            )
        print(f"|  | (compiling the C programs once: {compile_seconds(index, eta, where):.1f} s) |")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="one small claim (seconds)")
    parser.add_argument(
        "--no-paper", dest="paper", action="store_false",
        help="leave out the paper's claims (minutes: the way before them runs to its budget)",
    )  # fmt: skip
    parser.add_argument(
        "--budget", type=int, default=20_000_000, help="boxes per paper claim (20,000,000)"
    )
    a = parser.parse_args()
    main(a.quick, a.paper, a.budget)
