"""``verify.certify_jointly``'s witnesses against the simple way, and against ``certify``.

The joint claim has no closed-form best control, so every box carries a witness
control. Three ways, on the same claims, in the same process:

- certify: ``verify.certify``'s closed form (one row only: the best control of one row is
  known; the reference for what one row costs);
- joint, LP: the witness is the phase-one LP's at every box its parent's witness does
  not decide (``witnesses="lp"``, the simple way);
- joint: the parent's, then the best corner of U(x) over the box, then the LP only where
  a corner may not be best (the default).

Claims: the paper's (the command line's defaults, one eighth of the region by
symmetry; k = 1, SSA's claim, one obstacle, up to ``--budget`` boxes), the same with two
obstacles at once over the whole region (refuted), and the cruise control's headway with
a 10 m/s minimum speed, a leader at 11 m/s or more (proved; ``notebooks/any_robot.ipynb``,
section 7).
"Decided" is the share of the region's volume decided within the budget.

Run: python benchmarks/joint_witness.py [--quick] [--budget N]
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path
from typing import Any

from safefilter import CBF, SSA, StateIndex
from verify import certify, certify_jointly

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the examples package


def paper(budget: int, obstacles: int) -> tuple[str, Any, tuple, dict[str, Any], int]:
    from verify.__main__ import _parser, build_claim

    # one eighth of the region by symmetry for one obstacle; the reflection that moves one
    # obstacle into that eighth need not move a second there too, so two search it all
    argv = ["certify", "--k", "1"] + (["--no-symmetry"] if obstacles > 1 else [])
    args = _parser().parse_args(argv)
    _, _, index, x_box, o_box, where = build_claim(args)
    name = f"paper, k 1, {obstacles} obstacle{'s' * (obstacles > 1)}"
    boxes = (x_box, o_box)
    return name, SSA(index, eta=args.eta), boxes, {"where": where, "obstacles": obstacles}, budget


def cruise(budget: int) -> tuple[str, Any, tuple, dict[str, Any], int]:
    from examples import cruise_control

    car = cruise_control.system()
    headway = cruise_control.headway(car)
    slow = StateIndex(car, [10.0 - car.state[0]], name="min_speed")
    filt = CBF([headway, slow], gamma=cruise_control.GAMMA)
    where = [-headway.phi[0], -slow.phi[0]]
    boxes = (([10.0, 11.0, 0.0], [30.0, 30.0, 200.0]), None)
    return "cruise: headway + minimum speed", filt, boxes, {"where": where}, budget


def verdict(cert: Any) -> str:
    if cert.status == "unknown":
        return f"unknown ({100 * cert.proved_fraction:.1f}% decided)"
    return cert.status


def main(quick: bool = False, budget: int = 200_000) -> list[tuple[str, str, str, int, float]]:
    cases = [paper(budget, 1), paper(budget, 2), cruise(budget)]
    if quick:
        cases = [paper(5_000, 1), cruise(20_000)]
    rows = []
    print("| claim | way | verdict | boxes | seconds | us per box | speed-up |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: |")
    for name, filt, (x_box, o_box), kw, n in cases:
        ways: dict[str, Any] = {}
        if len(filt.indices) == 1 and kw.get("obstacles", 1) == 1:
            ways["certify"] = partial(
                certify, filt.indices[0], x_box, o_box, filt.decays[0], where=kw["where"],
                max_boxes=n,
            )  # fmt: skip
        for label, how in (("joint, LP", "lp"), ("joint", "auto")):
            ways[label] = partial(
                certify_jointly, filt, x_box, o_box, max_boxes=n, witnesses=how, **kw
            )
        certify_jointly(filt, x_box, o_box, max_boxes=1, **kw)  # build the C outside timing
        if "certify" in ways:
            certify(filt.indices[0], x_box, o_box, filt.decays[0], where=kw["where"], max_boxes=1)
        simple = None
        for way, run in ways.items():
            cert = run()
            seconds = cert.seconds
            simple = seconds if way == "joint, LP" else simple
            per_box = 1e6 * seconds / max(cert.boxes, 1)
            ratio = f"{simple / seconds:.1f}x" if simple and way == "joint" else ""
            rows.append((name, way, verdict(cert), cert.boxes, seconds))
            print(
                f"| {name} | {way} | {verdict(cert)} | {cert.boxes:,} | {seconds:.2f} | "
                f"{per_box:.0f} | {ratio} |",
                flush=True,
            )
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="two small claims (seconds)")
    parser.add_argument("--budget", type=int, default=200_000, help="boxes per run (200,000)")
    args = parser.parse_args()
    main(quick=args.quick, budget=args.budget)
