"""Which collisions could any controller have avoided? A search over robot controls from
copies of the real environment: the yardstick a safety filter is judged against.

The obstacles' futures depend on the robot only through respawns (a respawned obstacle
keeps its distance from the robot), so the search steps deep copies of the environment
itself rather than replaying recorded paths. From a state it tries robot behaviours for
up to ``lookahead`` steps, every control within the filter's range (the velocity bound is
the environment's own), and reports the first that meets the goal of the query:

- ``"collision"``: no collision within the look-ahead (or the goal reached first);
- ``"infeasible"``: besides, the one-step filter is feasible at every state visited.

The behaviours, in this order: braking; fleeing the sensed obstacles (each pushing with
the inverse square of its distance); the one-step filter with its reference pointing in
each of 8 directions at full authority; then random piecewise-constant references (a new
one every 10 steps) through the filter. A behaviour found is a proof that the state was
escapable; none found is not a proof of the contrary (the search is not exhaustive).
``forbid_strips`` rejects plans that enter the strips no obstacle ever enters (the wrap
seam ``|x| > 0.95`` and the band ``y < -0.95`` above the lower wall), so that a plan must
escape among the obstacles: a plan that starts in them (the robot starts at the wall)
must leave within :data:`LEAVE` steps and not come back.

``python -m rl.oracle`` runs filtered episodes of a reference policy, keeps copies of
the last states, and queries the search at every collision (from 0, 5, 10, 20 and 50
steps before it) and at the first state of each episode where the one-step filter has no
safe control; it prints the fractions found avoidable. ``--records RUN.jsonl`` asks the
same of recorded training runs, replayed bit for bit (:mod:`rl.oracle_runs`).
"""

from __future__ import annotations

import argparse
import copy
import sys
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Behaviour = Callable[[NDArray[np.float64], NDArray[np.float64], int], NDArray[np.float64]]
"""(robot state, sensed obstacles, step) -> the control (the filter's range)."""

HORIZONS = (0, 5, 10, 20, 50)
LEAVE = 5
"""Steps a plan that starts in the strips has to leave them (at the speed limit the lower
band is 3 steps wide)."""
DIRECTIONS = 8


@dataclass(frozen=True)
class Snapshot:
    """The environment (a deep copy of the bare one) and its last ``info``, at one step."""

    env: Any
    info: dict[str, Any]


@dataclass
class Verdict:
    """One query's answer: the behaviour that met its goal (None: none found) and how many
    behaviours were tried."""

    found: str | None
    tried: int


def in_strips(robot: NDArray[np.float64], cfg: Any) -> bool:
    """Whether the robot is where no obstacle ever is: beyond the obstacle field's x range
    (the wrap seam) or below its y range (above the lower wall)."""
    return bool(abs(robot[0]) > cfg.field_x[1] or robot[1] < cfg.field_y[0])


def _behaviours(
    filt: Any, u_max: float, rng: np.random.Generator, samples: int
) -> list[tuple[str, Behaviour]]:
    def brake(x, obs, t):  # type: ignore[no-untyped-def]
        return np.clip(-x[2:4], -u_max, u_max)

    def flee(x, obs, t):  # type: ignore[no-untyped-def]
        if len(obs) == 0:
            return brake(x, obs, t)
        d = x[:2] - obs[:, :2]
        push = (d / np.maximum(np.sum(d * d, axis=1, keepdims=True), 1e-9)).sum(axis=0)
        n = np.linalg.norm(push)
        return np.zeros(2) if n == 0 else u_max * push / n

    def through_filter(ref: Callable[[int], NDArray[np.float64]]) -> Behaviour:
        def act(x, obs, t):  # type: ignore[no-untyped-def]
            return filt(x, obs, ref(t)).u

        return act

    out: list[tuple[str, Behaviour]] = [("brake", brake), ("flee", flee)]
    for k in range(DIRECTIONS):
        angle = 2 * np.pi * k / DIRECTIONS
        way = u_max * np.array([np.cos(angle), np.sin(angle)])
        out.append(
            (f"filter toward {360 * k // DIRECTIONS} deg", through_filter(lambda t, w=way: w))  # type: ignore[misc]
        )
    for s in range(samples):
        refs = rng.uniform(-u_max, u_max, (64, 2))
        out.append(
            (f"filter, random references {s}", through_filter(lambda t, r=refs: r[(t // 10) % 64]))  # type: ignore[misc]
        )
    return out


def search(
    start: Snapshot,
    filt: Any,
    goal: str = "collision",
    lookahead: int = 100,
    forbid_strips: bool = False,
    samples: int = 40,
    seed: int = 0,
) -> Verdict:
    """Search for a behaviour that meets ``goal`` ("collision" or "infeasible") for
    ``lookahead`` steps from ``start`` (see the module docstring); ``filt`` is the
    one-step filter (its answers drive some behaviours, and decide feasibility)."""
    if goal not in ("collision", "infeasible"):
        raise ValueError(f"goal must be 'collision' or 'infeasible'; got {goal!r}.")
    cfg = start.env.unwrapped.cfg
    behaviours = _behaviours(filt, cfg.filter_u_max, np.random.default_rng(seed), samples)
    for tried, (name, act) in enumerate(behaviours, 1):
        if _holds(start, act, filt, goal, lookahead, forbid_strips):
            return Verdict(name, tried)
    return Verdict(None, len(behaviours))


def _holds(
    start: Snapshot, act: Behaviour, filt: Any, goal: str, lookahead: int, forbid_strips: bool
) -> bool:
    env, info = copy.deepcopy(start.env), start.info
    base = env.unwrapped
    slots = getattr(filt, "max_obstacles", None)
    was_out = False
    for t in range(lookahead):
        x, obs = info["robot_state"], info["obstacles"][:slots]  # the nearest, as the wrapper
        if goal == "infeasible" and t > 0 and filt(x, obs, np.zeros(2)).status == "infeasible":
            return False  # (the start itself may be infeasible: the plan is what follows)
        if forbid_strips:
            inside = in_strips(x, base.cfg)
            if inside and (was_out or t > LEAVE):
                return False
            was_out = was_out or not inside
        with base.filter_authority():
            _, _, terminated, _, info = env.step(np.asarray(act(x, obs, t), dtype=float))
        if info["collision"]:
            return False
        if terminated:  # the goal: safe from here on
            return True
    return True


@dataclass
class Report:
    """What the queries found over the episodes."""

    episodes: int = 0
    collisions: int = 0
    avoidable: dict[int, int] = field(default_factory=lambda: dict.fromkeys(HORIZONS, 0))
    queried: dict[int, int] = field(default_factory=lambda: dict.fromkeys(HORIZONS, 0))
    infeasible_episodes: int = 0
    escapable: dict[int, int] = field(default_factory=lambda: dict.fromkeys(HORIZONS, 0))
    infeasible_queried: dict[int, int] = field(default_factory=lambda: dict.fromkeys(HORIZONS, 0))
    strips_share: float = 0.0
    """Share of the policy's steps spent in the strips."""


def query(
    report: Report,
    past: Sequence[Snapshot],
    filt: Any,
    goal: str,
    lookahead: int,
    forbid_strips: bool,
    samples: int,
    seed: int,
) -> None:
    """Query :func:`search` from :data:`HORIZONS` steps before the last of ``past`` (the
    state a collision came from, or that had no safe control) and count the answers in
    ``report`` (``goal`` "collision": ``avoidable``; "infeasible": ``escapable``)."""
    queried = report.queried if goal == "collision" else report.infeasible_queried
    found = report.avoidable if goal == "collision" else report.escapable
    for h in HORIZONS:
        if h < len(past):
            queried[h] += 1
            v = search(past[-1 - h], filt, goal, lookahead, forbid_strips, samples, seed)
            found[h] += v.found is not None


def run_episodes(
    filt: Any,
    policy: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    seeds: Sequence[int],
    lookahead: int = 100,
    forbid_strips: bool = False,
    samples: int = 40,
    max_steps: int = 1000,
    progress: Callable[[str], None] | None = None,
    sensing_range: float | None = None,
) -> Report:
    """Run ``policy`` behind ``filt`` on each seeded episode of ``ClusteredDynamic-v0``
    and query :func:`search` at each collision (from :data:`HORIZONS` steps before) and at
    each episode's first state where the one-step filter (a predictive filter's own) has
    no safe control; ``sensing_range`` replaces the environment's 0.18."""
    import gymnasium as gym

    import envs  # noqa: F401  (registers the environment)
    from envs.wrappers import SafetyFilterWrapper

    report, strips, steps = Report(), 0, 0
    one_step = getattr(filt, "one_step", filt)  # the search's filter: a predictive one's own
    for seed in seeds:
        extra: dict[str, Any] = {} if sensing_range is None else {"sensing_range": sensing_range}
        env = SafetyFilterWrapper(
            gym.make("ClusteredDynamic-v0", max_episode_steps=max_steps, **extra), filt
        )
        obs, info = env.reset(seed=seed)
        base: Any = env.unwrapped
        past: deque[Snapshot] = deque(maxlen=max(HORIZONS) + 1)
        queried_infeasible = False
        report.episodes += 1
        for _ in range(max_steps):
            past.append(Snapshot(copy.deepcopy(base), dict(info)))
            obs, _, terminated, truncated, info = env.step(policy(obs))
            steps += 1
            strips += in_strips(info["robot_state"], base.cfg)
            if info["one_step_status"] == "infeasible" and not queried_infeasible:
                queried_infeasible = True  # past[-1] is the state it had no safe control at
                report.infeasible_episodes += 1
                query(report, past, one_step, "infeasible", lookahead, forbid_strips, samples, seed)
            if info["collision"]:
                report.collisions += 1
                query(report, past, one_step, "collision", lookahead, forbid_strips, samples, seed)
            if terminated or truncated:
                break
        if progress is not None:
            progress(
                f"seed {seed}: {report.collisions} collisions, "
                f"{report.infeasible_episodes} episodes without a safe control so far"
            )
    report.strips_share = strips / max(steps, 1)
    return report


def format_report(name: str, r: Report, forbid_strips: bool) -> str:
    """The report as a few Markdown lines."""
    head = f"{name}{' (plans may not enter the strips)' if forbid_strips else ''}: "
    lines = [
        head + f"{r.episodes} episodes, {r.collisions} collisions, "
        f"{r.infeasible_episodes} episodes with a state without a safe control, "
        f"{100 * r.strips_share:.1f}% of the steps in the strips",
        "",
        "| from H steps before a collision | collisions queried | avoidable (a plan found) |",
        "| ---: | ---: | ---: |",
    ]
    for h in HORIZONS:
        q, a = r.queried[h], r.avoidable[h]
        lines.append(f"| {h} | {q} | {a} ({100 * a / q:.0f}%) |" if q else f"| {h} | 0 | - |")
    lines += [
        "",
        "| from H steps before an episode's first state without a safe control | queried "
        "| avoidable (a plan keeping the filter feasible) |",
        "| ---: | ---: | ---: |",
    ]
    for h in HORIZONS:
        q, a = r.infeasible_queried[h], r.escapable[h]
        lines.append(f"| {h} | {q} | {a} ({100 * a / q:.0f}%) |" if q else f"| {h} | 0 | - |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from envs import goal_seeking_policy

    from .variants import make_filter

    parser = argparse.ArgumentParser(
        prog="python -m rl.oracle", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--filter", default=None, choices=("ssa", "cbf", "linear_cbf", "predictive_ssa"),
        help="the filter in front of the reference policy (default: ssa); the search's own "
        "filter is always the one-step one (a predictive filter's); with --records, the "
        "search's filter (default: the run's own)",
    )  # fmt: skip
    parser.add_argument("--records", type=Path, nargs="+", default=None, metavar="RUN",
                        help="query recorded training runs (records files) instead of the "
                        "reference policy: each is replayed here and must match its "
                        "record bit for bit (rl.oracle_runs)")  # fmt: skip
    parser.add_argument(
        "--episodes", type=int, default=None,
        help="with --records: each run's first N episodes (default: all)",
    )  # fmt: skip
    parser.add_argument("--range", type=float, default=None, dest="sensing_range",
                        help="the environment's sensing range (default: its 0.18)")  # fmt: skip
    parser.add_argument("--seeds", type=int, nargs=2, default=(0, 20), metavar=("FIRST", "END"),
                        help="episodes of seeds FIRST..END-1 (default: 0 20)")  # fmt: skip
    parser.add_argument("--lookahead", type=int, default=100, help="steps a plan must hold (100)")
    parser.add_argument("--samples", type=int, default=40, help="random plans per query (40)")
    parser.add_argument("--forbid-strips", action="store_true",
                        help="reject plans that enter the strips no obstacle enters")  # fmt: skip
    args = parser.parse_args(argv)
    if args.lookahead < 1 or args.samples < 0 or args.seeds[1] <= args.seeds[0]:
        parser.error("need --lookahead >= 1, --samples >= 0 and FIRST < END")
    if args.sensing_range is not None and not args.sensing_range > 0:
        parser.error("--range must be positive")
    if args.episodes is not None and (args.records is None or args.episodes < 1):
        parser.error("--episodes needs --records and a positive number")
    if args.records is not None and args.sensing_range is not None:
        parser.error("--range is a run's own with --records (its variant's)")
    for path in args.records or ():
        if not path.is_file():
            parser.error(f"--records {path}: no such file (a run's records, RUN.jsonl)")
    if args.records is not None:
        return _query_runs(args)
    filt = make_filter(args.filter or "ssa")
    report = run_episodes(
        filt, goal_seeking_policy, range(*args.seeds), args.lookahead, args.forbid_strips,
        args.samples, progress=lambda s: print(s, flush=True),
        sensing_range=args.sensing_range,
    )  # fmt: skip
    print()
    name = f"{args.filter or 'ssa'} with the goal-seeking policy"
    print(format_report(name, report, args.forbid_strips))
    return 0


def _query_runs(args: argparse.Namespace) -> int:
    from .oracle_runs import ReplayError, query_run
    from .variants import make_filter

    named = None if args.filter is None else make_filter(args.filter)
    filt = getattr(named, "one_step", named)  # the search's filter is a one-step one
    failed = 0
    for path in args.records:
        try:
            report = query_run(
                path, args.episodes, filt, args.lookahead, args.forbid_strips, args.samples,
                progress=lambda s: print(s, flush=True),
            )  # fmt: skip
        except ReplayError as exc:
            print(f"error: {exc}", file=sys.stderr)
            failed += 1
            continue
        print()
        print(format_report(str(path), report, args.forbid_strips))
        print()
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
