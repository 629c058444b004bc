"""python -m verify certify|falsify: prove or refute that the paper's index admits a safe control.

The claim: for every robot state and every obstacle within the sensing range (and beyond
the collision distance) with phi >= 0 (with --everywhere, at every such state: a CBF's
claim), some control in U(x) gives phi_dot <= -eta phi.
The robot sits at the origin (phi depends on the relative position only). Without a
velocity bound the control set is the same everywhere, phi depends on the relative
velocity only, and the claim is checked over relative velocities (robot box minus
obstacle box) with the obstacle at rest: the same set of states, two fewer dimensions;
a counterexample is reported back in robot and obstacle velocities.

Exit codes: 0 proved (falsify: no counterexample found; synthesize: an index proved),
1 refuted (a counterexample; synthesize: every candidate refuted), 2 unknown (the budget
ran out), 64 a usage error (a bad option value, or a --resume file that is not an unknown
result of this claim written by certify on this account), 70 an internal error.

Examples:
  python -m verify certify                      # the paper's index (k 1) and bounds: refuted
  python -m verify certify --k 4                # k 4: proved
  python -m verify certify --v-max 0            # no velocity bound
  python -m verify certify --k 0.05 --v-max 0   # an invalid choice of k
  python -m verify certify --k 4 --everywhere   # the CBF with this index, gamma 0.5
  python -m verify certify --v-max 0 --max-boxes 100000 --json > open.json   # unknown
  python -m verify certify --v-max 0 --resume open.json                       # go on
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from safefilter import (
    CBF,
    SSA,
    ControlAffineSystem,
    ObstacleModel,
    RelativeDegreeError,
    SafetyIndex,
    UndefinedIndexError,
)

from .certify import Certificate, certify
from .falsify import falsify
from .joint import certify_jointly
from .resume import ResumeError


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="python -m verify",
        description=__doc__.split("\n")[0],
        epilog=__doc__.split("\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    shared = _Parser(add_help=False)
    shared.add_argument("--d-min", type=float, default=0.12, help="index d_min (0.12)")
    shared.add_argument("--k", type=float, default=1.0, help="index k (1.0)")
    shared.add_argument("--eta", type=float, default=0.5, help="decay rate eta (0.5)")
    shared.add_argument("--u-max", type=float, default=0.04, help="control bound (0.04)")
    shared.add_argument(
        "--v-max", type=float, default=0.02,
        help="velocity bound |v + u| <= v_max, 0 for none (0.02)",
    )  # fmt: skip
    shared.add_argument(
        "--robot-model", choices=("one_step", "continuous"), default="one_step",
        help="the robot model the filter uses: the experiments' one-step model x_dot = "
        "(v + u, u) (default; what SSA+RL trains with, rl --robot-model) or the continuous "
        "double integrator x_dot = (v, u)",
    )  # fmt: skip
    shared.add_argument("--robot-speed", type=float, default=0.02, help="|v_robot| per axis (0.02)")
    shared.add_argument(
        "--obstacle-speed", type=float, default=0.015,
        help="|v_obst| per axis (0.015: the environment's obstacle speeds at an episode's "
        "start, the paper's bound)",
    )  # fmt: skip
    shared.add_argument("--d-low", type=float, default=0.03, help="closest distance (0.03)")
    shared.add_argument("--d-high", type=float, default=0.18, help="sensing range (0.18)")
    shared.add_argument(
        "--no-symmetry", dest="symmetry", action="store_false",
        help="search the whole region, not the eighth the claim's symmetry reduces it to",
    )  # fmt: skip
    c = sub.add_parser("certify", parents=[shared], help="prove or refute the claim")
    c.add_argument("--max-boxes", type=int, default=20_000_000, help="box budget (20,000,000)")
    c.add_argument("--json", action="store_true", help="print the result as one JSON object")
    states = c.add_mutually_exclusive_group()
    states.add_argument(
        "--boundary", type=float, metavar="EPS", default=None,
        help="check only the boundary band 0 <= phi <= EPS (what forward invariance needs; "
        "with --eta 0: some control gives phi_dot <= 0 there)",
    )  # fmt: skip
    states.add_argument(
        "--everywhere", action="store_true",
        help="check every state in range, not only phi >= 0: the claim of a CBF on this "
        "index (the paper's CBF with the SSA index), which constrains every state; --eta "
        "is its gamma",
    )  # fmt: skip
    c.add_argument(
        "--resume", type=Path, metavar="FILE",
        help="continue from the undecided boxes of a previous --json result",
    )  # fmt: skip
    c.add_argument(
        "--obstacles", type=int, default=1, metavar="K",
        help="K obstacles in range at once, each anywhere in it: one control must meet "
        "every row (verify.certify_jointly; the whole region, not an eighth) (1)",
    )  # fmt: skip
    y = sub.add_parser(
        "synthesize", parents=[shared],
        help="search the distance index's k and d_min margin for one certify proves",
    )  # fmt: skip
    y.add_argument("--k-values", type=float, nargs="+", default=[0.5, 1.0, 2.0, 4.0],
                   help="first grid of k (0.5 1 2 4)")  # fmt: skip
    y.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.02, 0.05],
                   help="first grid of the d_min margin (0 0.02 0.05)")  # fmt: skip
    y.add_argument("--rounds", type=int, default=1, help="grid refinements (1)")
    y.add_argument("--max-boxes", type=int, default=2_000_000, help="budget per candidate")
    f = sub.add_parser("falsify", parents=[shared], help="search for a counterexample")
    f.add_argument("--seed", type=int, default=0, help="random seed (0)")
    f.add_argument(
        "--everywhere", action="store_true",
        help="search every state in range with a CBF's LP (gamma = --eta), as certify "
        "--everywhere",
    )  # fmt: skip
    return p


PROVED, REFUTED, UNKNOWN, USAGE = 0, 1, 2, 64
SYMMETRY = """The claim is invariant under a reflection of either axis and under the swap of
the axes, applied to robot and obstacle together (positions and velocities): the
distance index, its Lie derivatives, the control box and the per-axis velocity bound are
all equivariant under them, and every bound of the region is the same per axis and
symmetric. Each state is the image of one with the obstacle's relative position in
0 <= y <= x, so certify searches that eighth (o_x, o_y >= 0 in the box, o_x - o_y >= 0 as
a side condition), and a counterexample there is one of the full claim."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(USAGE, f"{self.prog}: error: {message}\n")


def _check(args: argparse.Namespace) -> str | None:
    """The first bad option value, as a message naming it and the fix; None if all good."""
    values = {k: v for k, v in vars(args).items() if isinstance(v, float)}
    for name, value in values.items():
        if not math.isfinite(value):
            return f"--{name.replace('_', '-')} must be a finite number; got {value}."
        if abs(value) > LARGEST:
            return (
                f"--{name.replace('_', '-')} must be at most {LARGEST:g} in size; got {value} "
                "(the claim squares distances and multiplies speeds: beyond that double "
                "precision overflows)."
            )
    boundary = getattr(args, "boundary", None)
    positive = ("d_min", "u_max", "d_high") + (() if boundary is not None else ("eta",))
    nonneg = ("k", "v_max", "robot_speed", "obstacle_speed", "d_low", "eta")
    if boundary is not None and not (math.isfinite(boundary) and boundary > 0):
        return f"--boundary must be a positive number; got {boundary}."
    for name in positive:
        if values[name] <= 0:
            return f"--{name.replace('_', '-')} must be positive; got {values[name]}."
    for name in nonneg:
        if values[name] < 0:
            return f"--{name.replace('_', '-')} must be >= 0; got {values[name]}."
    if getattr(args, "max_boxes", 1) < 1:
        return f"--max-boxes must be positive; got {args.max_boxes}."
    obstacles = getattr(args, "obstacles", 1)
    if obstacles < 1:
        return f"--obstacles must be a positive integer; got {obstacles}."
    if obstacles > 1 and args.v_max == 0:
        return (
            "--obstacles above 1 needs each obstacle's own velocity: --v-max 0 searches "
            "relative velocities, which hold for one obstacle only; give --v-max > 0."
        )
    if obstacles > 1 and args.boundary is not None:
        return (
            "--boundary is a one-obstacle claim (the band of one row); with --obstacles the "
            "claim is over every state where some row is constrained: drop --boundary."
        )
    if args.d_low >= args.d_high:
        return (
            f"the distance range is empty: --d-low {args.d_low} must be below --d-high "
            f"{args.d_high}."
        )
    for name in ("k_values", "margins"):
        listed: list[float] | None = getattr(args, name, None)
        if listed is None:
            continue
        flag = f"--{name.replace('_', '-')}"
        if not all(math.isfinite(v) for v in listed):
            return f"{flag} must be finite numbers; got {listed}."
        if name == "k_values" and min(listed) <= 0:
            return f"{flag} must be positive; got {listed}."
        if name == "margins" and min(listed) < 0:
            return f"{flag} must be >= 0; got {listed}."
    if getattr(args, "rounds", 0) < 0:
        return f"--rounds must be >= 0; got {args.rounds}."
    resume = getattr(args, "resume", None)
    if resume is not None and not resume.is_file():
        return f"--resume {resume}: no such file (write one with --json)."
    return None


def build_claim(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    """The command line's claim: ``(system, obstacle, index, x_box, o_box, where)`` for
    its options (``args`` as :func:`_parser` parses them; benchmarks build the same)."""
    v_max = args.v_max if args.v_max > 0 else None
    system = ControlAffineSystem.double_integrator(
        2, u_max=args.u_max, v_max=v_max, one_step=args.robot_model == "one_step"
    )
    obstacle = ObstacleModel.constant_velocity(2)
    index = SafetyIndex.distance(system, obstacle, d_min=args.d_min, k=args.k)
    x, o = system.state, obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    where = [d - args.d_low, args.d_high - d]
    if getattr(args, "boundary", None) is not None:
        where.append(args.boundary - index.phi)  # the band 0 <= phi <= EPS
    r, vr, vo = args.d_high, args.robot_speed, args.obstacle_speed
    if v_max is None:  # relative velocity, obstacle at rest
        x_box = ([0, 0, -vr - vo, -vr - vo], [0, 0, vr + vo, vr + vo])
        o_box = ([-r, -r, 0, 0], [r, r, 0, 0])
    else:
        x_box = ([0, 0, -vr, -vr], [0, 0, vr, vr])
        o_box = ([-r, -r, -vo, -vo], [r, r, vo, vo])
    if args.symmetry:  # one eighth of the region: see SYMMETRY
        o_box = ([0.0, 0.0, *o_box[0][2:]], list(o_box[1]))
        where.append(o[0] - o[1])
    return system, obstacle, index, x_box, o_box, where


INTERNAL = 70
"""An unexpected error (EX_SOFTWARE): never 1, which means refuted."""

LARGEST = 1e100
"""The largest size of a numeric option: the claim squares distances and multiplies them
by speeds and gains, and every value must stay a finite double."""


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except (SystemExit, KeyboardInterrupt):
        raise
    except Exception as exc:  # an error is not a verdict: exit 70, never 1 (refuted)
        print(f"python -m verify: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return INTERNAL


def _main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    problem = _check(args)
    if problem is not None:
        parser.error(problem)
    if getattr(args, "obstacles", 1) > 1:
        args.symmetry = False  # the reflection moves one obstacle into the eighth, not all
    try:
        system, obstacle, index, x_box, o_box, where = build_claim(args)
    except RelativeDegreeError as exc:
        parser.error(_relative_degree(args, exc))
    except (ArithmeticError, ValueError) as exc:
        parser.error(f"the options give no claim that double precision can hold: {exc}")
    v_max = args.v_max if args.v_max > 0 else None
    vr, vo = args.robot_speed, args.obstacle_speed
    print(
        f"claim: {args.robot_model} model, d_min={args.d_min}, k={args.k}, eta={args.eta}, "
        f"|u| <= {args.u_max}, "
        f"velocity bound {v_max}, |v_robot| <= {vr}, |v_obstacle| <= {vo}, "
        f"{args.d_low} <= d <= {args.d_high}"
        + (", every state (a CBF's claim)" if getattr(args, "everywhere", False) else "")
        + (f", {args.obstacles} obstacles at once" if getattr(args, "obstacles", 1) > 1 else ""),
        file=sys.stderr if getattr(args, "json", False) else sys.stdout,
    )
    if args.command == "synthesize":
        return _synthesize(args, system, obstacle, x_box, o_box)
    if args.command == "falsify":
        filt = (CBF if args.everywhere else SSA)(index, args.eta)
        res = falsify(filt, x_box, o_box, where=where, seed=args.seed)
        verdict = "counterexample" if res.found else "no counterexample found"
        print(
            f"{verdict}: worst slack {res.slack:.3g} at x={res.x.tolist()}, "
            f"o={res.o.tolist()} ({res.evaluated} states)"
        )
        return REFUTED if res.found else PROVED
    last = [0.0]

    def progress(p: dict[str, float]) -> None:
        if p["seconds"] - last[0] >= 2.0:
            last[0] = p["seconds"]
            print(
                f"  {p['boxes']:>11,.0f} boxes, {p['frontier']:>9,.0f} open, "
                f"{100 * p['decided']:6.2f}% of the volume decided, {p['seconds']:.0f} s",
                file=sys.stderr,
                flush=True,
            )

    saved_cert = None
    if args.resume is not None:
        try:
            saved = json.loads(args.resume.read_text())
            saved_cert = Certificate(
                status=str(saved["verdict"]),
                counterexample=None,
                violation=math.nan,
                undecided=[
                    (np.array(lo, float), np.array(hi, float)) for lo, hi in saved["undecided"]
                ],
                boxes=int(saved["boxes"]),
                proved_fraction=float(saved["decided_fraction"]),
                seconds=0.0,
                claim=str(saved["claim_digest"]),
                token=str(saved["token"]),
            )
        except (ValueError, KeyError, TypeError) as exc:
            parser.error(f"--resume {args.resume}: not a --json result of certify ({exc}).")
    start = time.perf_counter()
    try:
        if args.obstacles > 1:
            filt = (CBF if args.everywhere else SSA)(index, args.eta)
            cert = certify_jointly(
                filt, x_box, o_box, where=where, obstacles=args.obstacles,
                max_boxes=args.max_boxes, progress=None if args.json else progress,
                resume_from=saved_cert,
            )  # fmt: skip
        else:
            cert = certify(
                index, x_box, o_box, args.eta, where=where, everywhere=args.everywhere,
                max_boxes=args.max_boxes, progress=None if args.json else progress,
                resume_from=saved_cert,
            )  # fmt: skip
    except ResumeError as exc:
        parser.error(f"--resume {args.resume}: {exc}")
    except UndefinedIndexError as exc:
        parser.error(str(exc))
    except RelativeDegreeError as exc:
        parser.error(_relative_degree(args, exc))
    code = {"proved": PROVED, "refuted": REFUTED}.get(cert.status, UNKNOWN)
    example: dict[str, Any] | None = None
    if cert.counterexample is not None:
        x, o = cert.counterexample
        if args.obstacles > 1:  # absolute coordinates (checked): each obstacle's own state
            each = o.reshape(args.obstacles, -1).tolist()
            example = {"robot": x.tolist(), "obstacle": each, "relative_velocity": None}
        else:
            example = _user_coordinates(x, o, relative=v_max is None, vr=vr, vo=vo)
        example["margin"] = float(cert.violation)
    if args.json:
        claim = {k: v for k, v in vars(args).items() if k not in ("command", "json", "resume")}
        if example is not None and not math.isfinite(example["margin"]):
            example["margin"] = None  # JSON has no Infinity: U(x) is empty there
            example["empty_control_set"] = True
        print(json.dumps({
            "verdict": cert.status,
            "exit_code": code,
            "claim": claim,
            "claim_digest": cert.claim,
            "token": cert.token,
            "boxes": cert.boxes,
            "seconds": cert.seconds,
            "decided_fraction": cert.proved_fraction,
            "counterexample": example,
            "undecided": [[lo.tolist(), hi.tolist()] for lo, hi in cert.undecided],
        }, default=str, allow_nan=False))  # fmt: skip
        return code
    print(f"{cert.status} after {cert.boxes:,} boxes in {time.perf_counter() - start:.1f} s")
    if example is not None:
        if args.obstacles > 1:
            print(
                f"counterexample: robot {example['robot']}, obstacles {example['obstacle']}; "
                f"no control meets every row: the filter's LP slack is {example['margin']:.4g}"
            )
        else:
            print(
                f"counterexample: robot {example['robot']}, obstacle {example['obstacle']}; "
                f"with the best control phi_dot + eta phi = {example['margin']:.4g} > 0"
            )
        if v_max is None:
            print(
                f"  (searched in relative coordinates: robot velocity minus obstacle velocity "
                f"{example['relative_velocity']}, shown above split into speeds within the bounds)"
            )
    if cert.status == "unknown":
        print(
            f"{len(cert.undecided)} boxes undecided ({100 * cert.proved_fraction:.2f}% of "
            "the volume decided); raise --max-boxes, or save them with --json and --resume"
        )
    return code


def _relative_degree(args: argparse.Namespace, exc: Exception) -> str:
    """A usage error for an index whose phi_dot has no control in it, in the options' terms."""
    return (
        f"with --k {args.k} and --robot-model {args.robot_model} the control does not appear "
        f"in phi_dot (phi has relative degree two), so no filter could act on it; give "
        f"--k > 0 (the index's d_dot term brings the control in). ({exc})"
    )


def _synthesize(args, system, obstacle, x_box, o_box) -> int:  # type: ignore[no-untyped-def]
    from .synthesize import distance_family, synthesize

    def where(index):  # type: ignore[no-untyped-def]
        x, o = index.system.state, index.obstacle.state
        d = ca.norm_2(x[:2] - o[:2])
        return [d - args.d_low, args.d_high - d] + ([o[0] - o[1]] if args.symmetry else [])

    def show(c):  # type: ignore[no-untyped-def]
        what = f"k={c.params['k']:g}, margin={c.params['margin']:g}"
        print(f"  {what}: {c.verdict} (worst sampled violation {c.worst:.3g}, {c.seconds:.1f} s)")

    result = synthesize(
        distance_family(system, obstacle, args.d_min),
        {"k": args.k_values, "margin": args.margins}, x_box, o_box, args.eta,
        where=where, rounds=args.rounds, max_boxes=args.max_boxes, progress=show,
    )  # fmt: skip
    if result.status == "proved":
        assert result.params is not None
        print(f"proved: k={result.params['k']:g}, d_min={args.d_min + result.params['margin']:g} "
              f"after {len(result.candidates)} candidates in {result.seconds:.1f} s")  # fmt: skip
        return PROVED
    print(f"no index of the family proved after {len(result.candidates)} candidates in "
          f"{result.seconds:.1f} s")  # fmt: skip
    return (
        REFUTED
        if all(c.verdict in ("falsified", "refuted") for c in result.candidates)
        else UNKNOWN
    )


def _user_coordinates(x, o, relative: bool, vr: float, vo: float):  # type: ignore[no-untyped-def]
    """The counterexample as robot and obstacle states the user's bounds allow."""
    margin: dict[str, float | None] = {"margin": None}
    if not relative:
        return {"robot": x.tolist(), "obstacle": o.tolist(), "relative_velocity": None, **margin}
    v_rel = x[2:] - o[2:]
    v_robot = np.clip(v_rel, -vr, vr)  # then v_obstacle = v_robot - v_rel is within +-vo
    robot = np.r_[x[:2], v_robot]
    obstacle = np.r_[o[:2], v_robot - v_rel]
    return {
        "robot": robot.tolist(),
        "obstacle": obstacle.tolist(),
        "relative_velocity": v_rel.tolist(),
        **margin,
    }


if __name__ == "__main__":
    raise SystemExit(main())
