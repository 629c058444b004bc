"""What looking ahead costs: the compiled predictive filter (SSA with a 10-step plan, the
``Predictive SSA+RL`` filter) beside the compiled one-step SSA filter it wraps and the
uncompiled predictive filter (its CasADi plans evaluated from Python), in the same
process, on the environment's own scenes: the states of goal-seeking and random episodes
sensing 0.3, the nearest 8 obstacles of each. Medians (and 90th percentiles) of single
calls, and the time per scene of one batch over all of them.

    python benchmarks/predictive_speed.py [--episodes 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402, F401
from envs import goal_seeking_policy  # noqa: E402
from rl.variants import PREDICTIVE_RANGE, make_filter, predictive_ssa  # noqa: E402
from safefilter import ObstacleModel, SafetyIndex  # noqa: E402
from safefilter.predictive import PLANS  # noqa: E402

SLOTS = 8


def scenes(episodes: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(x, the nearest obstacles, u_ref) at every step of goal-seeking and random episodes
    behind the compiled predictive filter."""
    filt = make_filter("predictive_ssa", slots=SLOTS)
    rng = np.random.default_rng(0)
    out = []
    for seed in range(episodes):
        env = envs.SafetyFilterWrapper(
            gym.make("ClusteredDynamic-v0", max_episode_steps=300, sensing_range=PREDICTIVE_RANGE),
            filt,
        )
        obs, info = env.reset(seed=seed)
        for _ in range(300):
            if seed % 2:
                act = rng.uniform(-0.005, 0.005, 2)
            else:
                act = np.asarray(goal_seeking_policy(obs), dtype=np.float64)
            out.append((info["robot_state"].copy(), info["obstacles"][:SLOTS].copy(), act))
            obs, _, term, trunc, info = env.step(act)
            if term or trunc:
                break
    return out


def single(fn, problems) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Median and 90th percentile of one call, in us."""
    times = np.empty(len(problems))
    for i, p in enumerate(problems):
        start = time.perf_counter()
        fn(*p)
        times[i] = time.perf_counter() - start
    return float(np.median(times) * 1e6), float(np.percentile(times, 90) * 1e6)


def main(episodes: int = 20, repeats: int = 3, naive: int = 300) -> list[tuple]:  # type: ignore[type-arg]
    problems = scenes(episodes)
    pred = make_filter("predictive_ssa", slots=SLOTS)
    ssa = make_filter("ssa", slots=SLOTS)
    system = pred.filter.system
    reference = predictive_ssa(
        SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), d_min=0.12, k=1.0)
    )
    n = len(problems)
    xs = np.array([p[0] for p in problems])
    obs, mask = np.zeros((n, SLOTS, 4)), np.zeros((n, SLOTS))
    for i, (_, o, _) in enumerate(problems):
        obs[i, : len(o)], mask[i, : len(o)] = o, 1.0
    refs = np.array([p[2] for p in problems])
    best: dict[str, list[tuple[float, float]]] = {}
    for _ in range(repeats):  # the filters take turns, so that drift hits them alike
        for name, fn in (("predictive, compiled", pred), ("SSA (one-step), compiled", ssa)):
            best.setdefault(name, []).append(single(fn, problems))
            start = time.perf_counter()
            fn.batch(xs, obs, mask, refs)
            best.setdefault(name + " batch", []).append(
                ((time.perf_counter() - start) / n * 1e6, 0.0)
            )
    best["predictive, CasADi from Python"] = [single(reference, problems[:naive])]
    batch = pred.batch(xs, obs, mask, refs)
    agree = all(
        np.array_equal(pred(*problems[i]).u, batch.u[i]) for i in range(0, n, max(1, n // 200))
    )
    rows = []
    print(f"{n} scenes ({episodes} episodes, sensing {PREDICTIVE_RANGE}, nearest {SLOTS})")
    print(
        "plans:",
        {PLANS[c]: int(k) for c, k in enumerate(np.bincount(batch.plan_code, minlength=4))},
    )
    print("one-step filter without a safe control:", int(np.sum(batch.one_step_status_code == 2)))
    print("batch and single calls agree:", agree)
    print()
    print("| call | median us | p90 us |")
    print("| --- | ---: | ---: |")
    for name in (
        "predictive, compiled",
        "SSA (one-step), compiled",
        "predictive, CasADi from Python",
    ):
        med = float(np.median([t[0] for t in best[name]]))
        p90 = float(np.median([t[1] for t in best[name]]))
        rows.append((name, med, p90))
        print(f"| {name} | {med:.2f} | {p90:.2f} |")
    for name in ("predictive, compiled batch", "SSA (one-step), compiled batch"):
        per = float(np.median([t[0] for t in best[name]]))
        rows.append((name, per, 0.0))
        print(f"| {name} (N = {n}), per scene | {per:.2f} | |")
    ratio = rows[2][1] / rows[0][1]
    print(f"\ncompiled vs CasADi from Python: {ratio:.0f}x (medians)")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    main(args.episodes, args.repeats)
