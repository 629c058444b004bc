"""What naming the conflict costs: the compiled SSA filter of the paper built with and
without it (``compile(conflicts=False)``), in the same process, on the same random
crowded scenes (2 to 6 obstacles just outside the collision distance), split into the
infeasible ones (where the C code copies out the phase-one optimum's tight rows) and the
feasible ones (where it does nothing more). Times per call: single calls and one batch,
medians of repeated runs, and the difference.

    python benchmarks/conflict_cost.py [--scenes 4000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from safefilter import SSA, ControlAffineSystem, ObstacleModel, SafetyIndex  # noqa: E402


def crowded(rng: np.random.Generator, n: int, slots: int = 6) -> tuple[np.ndarray, ...]:
    """n scenes: the robot at the origin, 2 to ``slots`` obstacles close around it."""
    xs, obstacles, mask = np.zeros((n, 4)), np.zeros((n, slots, 4)), np.zeros((n, slots))
    for i in range(n):
        xs[i, 2:] = rng.uniform(-0.02, 0.02, 2)
        k = int(rng.integers(2, slots + 1))
        angle, r = rng.uniform(0, 2 * np.pi, k), rng.uniform(0.04, 0.1, k)
        obstacles[i, :k] = np.c_[
            r * np.cos(angle), r * np.sin(angle), rng.uniform(-0.015, 0.015, (k, 2))
        ]
        mask[i, :k] = 1
    return xs, obstacles, mask


def _times(builds: dict, scenes: tuple, repeats: int) -> dict[str, tuple[float, float]]:  # type: ignore[type-arg]
    """Median us per call (single calls, then per scene of one batch) of each build,
    the builds taking turns so that drift of the machine hits both alike."""
    x, o, m, u = scenes
    singles = [(x[i], o[i][m[i] != 0], u[i]) for i in range(min(len(x), 500))]
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name in builds}
    for _ in range(repeats):
        for name, compiled in builds.items():
            start = time.perf_counter()
            for one in singles:
                compiled(*one)
            mid = time.perf_counter()
            compiled.batch(x, o, m, u)
            end = time.perf_counter()
            runs[name].append((1e6 * (mid - start) / len(singles), 1e6 * (end - mid) / len(x)))
    return {name: tuple(np.median(np.array(r), axis=0)) for name, r in runs.items()}  # type: ignore[misc]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=4000, help="random scenes")
    parser.add_argument("--repeats", type=int, default=7, help="timing repeats (median)")
    args = parser.parse_args(argv)
    if args.scenes < 10 or args.repeats < 1:
        parser.error("--scenes must be at least 10 and --repeats positive")
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=0.02)
    index = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), d_min=0.12, k=1.0)
    filt = SSA(index, eta=0.5)
    named, plain = filt.compile(max_obstacles=6), filt.compile(max_obstacles=6, conflicts=False)
    xs, obstacles, mask = crowded(np.random.default_rng(0), args.scenes)
    u_ref = np.zeros((args.scenes, 2))
    status = named.batch(xs, obstacles, mask, u_ref).status_code
    print(f"{args.scenes} scenes: {int((status == 2).sum())} infeasible, "
          f"{int((status != 2).sum())} feasible\n")  # fmt: skip
    print("| scenes | build | single call (us) | batch (us per scene) |")
    print("| --- | --- | ---: | ---: |")
    builds = {"without the conflict": plain, "with the conflict": named}
    for label, pick in (("infeasible", status == 2), ("feasible", status != 2)):
        scenes = (xs[pick], obstacles[pick], mask[pick], u_ref[pick])
        row = _times(builds, scenes, args.repeats)
        for name, (single, batch) in row.items():
            print(f"| {label} | {name} | {single:.3f} | {batch:.3f} |")
        extra = [row["with the conflict"][j] - row["without the conflict"][j] for j in (0, 1)]
        print(f"| {label} | difference | {extra[0]:+.3f} | {extra[1]:+.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
