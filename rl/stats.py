"""Paired comparisons of two table rows over the seeds they share.

Runs of two variants with the same seed share the seed's initial actor and environment
stream, so their difference per seed is the comparison to make (not two overlapping
intervals). For each metric of Table I (success, collision and failure rates and the mean
reward over a run's first N episodes): the mean paired difference, a percentile bootstrap
interval over seeds, and Wilcoxon's signed-rank test (scipy; exact for small samples);
:func:`holm` corrects a family of p-values; :func:`power` is the test's power to find a
given difference with a given number of seeds. :func:`aggregate` adds rliable's measures
(the interquartile mean and the probability of improvement), computed with scipy.

    python -m rl.stats OUT "SSA+RL" "SSA+RL (bootstrap-terminal)" [--episodes 50]
    python -m rl.stats results/final "SSA+RL" "SSA+RL" --out-b results/precision-float32
    python -m rl.stats results/final-bf16 --every-row --out-b results/final

(``--out-b``: row b's runs come from another results directory, e.g. the same variant
trained another way; ``--every-row``: every row the two directories share, each run
paired with the same row and seed, e.g. one sweep in two precisions.)
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("success", "collision", "failure", "reward")


@dataclass(frozen=True)
class Paired:
    """One metric's paired comparison (b minus a) over ``n`` shared seeds."""

    metric: str
    n: int
    mean_a: float
    mean_b: float
    diff: float
    ci: tuple[float, float]
    p_value: float
    higher: int
    lower: int


def per_run(records: list[dict[str, Any]], episodes: int) -> dict[str, float]:
    """A run's Table I numbers over its first ``episodes`` episodes (rates in %)."""
    first = records[:episodes]
    n = len(first)
    rate = {k: 100.0 * sum(r["outcome"] == k for r in first) / n for k in METRICS[:3]}
    return {**rate, "reward": float(np.mean([r["reward"] for r in first]))}


def finished(
    runs: list[tuple[int, list[dict[str, Any]]]], episodes: int
) -> dict[int, dict[str, float]]:
    """A row's runs that have ``episodes`` episodes, by seed: their Table I numbers."""
    return {s: per_run(r, episodes) for s, r in runs if len(r) >= episodes}


def shared(
    a: dict[int, dict[str, float]], b: dict[int, dict[str, float]], metric: str
) -> tuple[np.ndarray, np.ndarray]:
    """``metric`` of a and of b over the seeds both have, in seed order."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise ValueError("the two rows share no seed: compare them over the same seeds")
    return np.array([a[s][metric] for s in seeds]), np.array([b[s][metric] for s in seeds])


def paired(
    a: dict[int, dict[str, float]],
    b: dict[int, dict[str, float]],
    metric: str,
    resamples: int = 10_000,
    seed: int = 0,
) -> Paired:
    """b - a over the seeds both have, with a bootstrap CI and a signed-rank test."""
    from scipy.stats import wilcoxon

    x, y = shared(a, b, metric)
    d = y - x
    rng = np.random.default_rng(seed)
    boots = rng.choice(d, size=(resamples, len(d)), replace=True).mean(axis=1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    p = 1.0 if np.all(d == 0) else float(wilcoxon(d, zero_method="wilcox").pvalue)
    return Paired(metric, len(x), float(x.mean()), float(y.mean()), float(d.mean()),
                  (float(lo), float(hi)), p, int((d > 0).sum()), int((d < 0).sum()))  # fmt: skip


@dataclass(frozen=True)
class Aggregate:
    """rliable's aggregate view of two rows (Agarwal et al., "Deep RL at the edge of the
    statistical precipice", 2021) on one metric: each row's interquartile mean and the
    probability of improvement, each with a 95% percentile bootstrap interval."""

    metric: str
    n: int
    iqm_a: float
    ci_a: tuple[float, float]
    iqm_b: float
    ci_b: tuple[float, float]
    improvement: float
    """P(a run of b is better than a run of a in the claimed direction), ties half."""
    ci_improvement: tuple[float, float]


def iqm(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """The interquartile mean: the mean of the middle half (rliable's ``aggregate_iqm``)."""
    from scipy.stats import trim_mean

    return np.asarray(trim_mean(values, proportiontocut=0.25, axis=axis))


def improvement(better: np.ndarray, worse: np.ndarray, axis: int = -1) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 for X drawn from ``better`` and Y from ``worse``: the
    Mann-Whitney U statistic over n m, rliable's ``probability_of_improvement`` on one task."""
    x = np.moveaxis(np.asarray(better, dtype=float), axis, -1)[..., :, None]
    y = np.moveaxis(np.asarray(worse, dtype=float), axis, -1)[..., None, :]
    return np.asarray(((x > y) + 0.5 * (x == y)).mean(axis=(-2, -1)))


def aggregate(
    a: dict[int, dict[str, float]],
    b: dict[int, dict[str, float]],
    metric: str,
    sign: int,
    resamples: int = 10_000,
    seed: int = 0,
) -> Aggregate:
    """IQMs of a and b over the seeds both have (the runs the paired test compares), and
    the probability that b improves on a where ``sign`` says which way is better (+1:
    higher, -1: lower). The intervals resample each row's runs independently, as
    rliable's stratified bootstrap does with one task; they ignore the pairing."""
    from scipy.stats import bootstrap

    if sign not in (-1, 1):
        raise ValueError(f"sign must be +1 (higher is better) or -1 (lower is), not {sign!r}")
    x, y = shared(a, b, metric)

    def interval(samples: tuple[np.ndarray, ...], stat: Any, k: int) -> tuple[float, float]:
        if all(np.all(v == v[0]) for v in samples):  # one value: the interval is a point
            value = float(stat(*samples))
            return value, value
        rng = np.random.default_rng([seed, k])
        res = bootstrap(samples, stat, paired=False, vectorized=True, n_resamples=resamples,
                        method="percentile", random_state=rng)  # fmt: skip
        return float(res.confidence_interval.low), float(res.confidence_interval.high)

    def better(yb: np.ndarray, xa: np.ndarray, axis: int = -1) -> np.ndarray:
        return improvement(sign * yb, sign * xa, axis)

    return Aggregate(
        metric, len(x),
        float(iqm(x)), interval((x,), iqm, 0),
        float(iqm(y)), interval((y,), iqm, 1),
        float(better(y, x)), interval((y, x), better, 2),
    )  # fmt: skip


def power(
    diffs: np.ndarray,
    effect: float,
    n: int,
    alpha: float = 0.05,
    resamples: int = 2_000,
    seed: int = 0,
) -> float:
    """The power of :func:`paired`'s test to find a mean difference of ``effect`` with
    ``n`` seeds: the share of ``resamples`` bootstrap samples of ``n`` paired differences,
    drawn from the observed ``diffs`` shifted to mean ``effect`` (their spread and shape
    kept), whose Wilcoxon p is below ``alpha`` with the sign of ``effect``. The p is the
    normal approximation (with the tie correction), which is what :func:`paired`'s test
    uses on differences with ties from 14 seeds on (scipy's ``method="auto"``; below that
    it permutes exhaustively, too slow to repeat thousands of times).

    Raises:
        ValueError: fewer than two differences, or ``effect`` zero (no direction to find).
    """
    from scipy.stats import wilcoxon

    d = np.asarray(diffs, dtype=float)
    if d.size < 2:
        raise ValueError(f"power needs at least two paired differences; got {d.size}")
    if effect == 0:
        raise ValueError("power of finding a zero effect is not defined: give effect != 0")
    rng = np.random.default_rng(seed)
    sample = rng.choice(d - d.mean() + effect, size=(resamples, n), replace=True)
    with np.errstate(invalid="ignore", divide="ignore"):  # an all-zero sample: p is nan
        p = wilcoxon(sample, axis=1, zero_method="wilcox", method="asymptotic").pvalue
    found = (p < alpha) & (np.sign(sample.mean(axis=1)) == np.sign(effect))
    return float(found.mean())


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (same order as given)."""
    order = np.argsort(p_values)
    m = len(p_values)
    adjusted = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted.tolist()


def compare_rows(
    out: Path, row_a: str, row_b: str, episodes: int = 50, out_b: Path | None = None
) -> list[Paired]:
    """Every Table I metric of two rows of the tables under ``out`` (row b's under
    ``out_b`` if given), paired by seed."""
    from .tables import load_runs

    found = []
    for row, where in ((row_a, out), (row_b, out_b or out)):
        runs = load_runs(where)
        if row not in runs:
            raise SystemExit(f"no runs of {row!r} under {where}/records; rows: {sorted(runs)}")
        found.append(finished(runs[row], episodes))
    return [paired(found[0], found[1], m) for m in METRICS]


def compare_sweeps(out: Path, out_b: Path, episodes: int = 50) -> tuple[list[Paired], list[str]]:
    """Every Table I metric of two whole sweeps (e.g. the same sweep in two precisions):
    each run under ``out_b`` paired with the run of the same row and seed under ``out``,
    over every row both have; and those rows."""
    from .tables import load_runs

    a_runs, b_runs = load_runs(out), load_runs(out_b)
    a: dict[int, dict[str, float]] = {}
    b: dict[int, dict[str, float]] = {}
    rows = []
    for row in sorted(set(a_runs) & set(b_runs)):
        mine, theirs = finished(a_runs[row], episodes), finished(b_runs[row], episodes)
        both = sorted(set(mine) & set(theirs))
        rows += [row] if both else []
        for seed in both:
            a[len(a)], b[len(b)] = mine[seed], theirs[seed]
    if not a:
        raise SystemExit(f"{out} and {out_b} share no finished run (the same row and seed)")
    return [paired(a, b, m) for m in METRICS], rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m rl.stats", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("out", type=Path, help="results directory (records under OUT/records)")
    parser.add_argument("row_a", nargs="?", help='a table row, e.g. "SSA+RL"')
    parser.add_argument("row_b", nargs="?", help='another, e.g. "SSA+RL (bootstrap-terminal)"')
    parser.add_argument("--episodes", type=int, default=50, help="first episodes per run (50)")
    parser.add_argument("--out-b", type=Path, default=None, help="row b's results directory")
    parser.add_argument(
        "--every-row", action="store_true",
        help="instead of two rows: every run under --out-b against the run of the same row "
        "and seed under OUT, over every row both have (two sweeps as a whole)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.every_row:
        if args.out_b is None:
            parser.error("--every-row compares OUT with another sweep: give it as --out-b")
        if args.row_a or args.row_b:
            parser.error("--every-row compares every row both sweeps have: give no rows")
        rows, names = compare_sweeps(args.out, args.out_b, args.episodes)
        print(f"{args.out_b} minus {args.out}, paired by row and seed ({rows[0].n} runs of "
              f"{len(names)} rows: {', '.join(names)}; first {args.episodes} "
              "episodes)\n")  # fmt: skip
        unit = "runs"
    else:
        if not (args.row_a and args.row_b):
            parser.error("give two rows (ROW_A ROW_B), or --every-row with --out-b")
        rows = compare_rows(args.out, args.row_a, args.row_b, args.episodes, args.out_b)
        print(f"{args.row_b} minus {args.row_a}, paired by seed ({rows[0].n} seeds, first "
              f"{args.episodes} episodes)\n")  # fmt: skip
        unit = "seeds"
    holm_p = holm([r.p_value for r in rows])
    print(
        f"| metric | a | b | b - a [95% bootstrap CI] | {unit} b > a / b < a | Wilcoxon p "
        "| Holm p |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r, hp in zip(rows, holm_p, strict=True):
        print(f"| {r.metric} | {r.mean_a:.1f} | {r.mean_b:.1f} | {r.diff:+.1f} "
              f"[{r.ci[0]:+.1f}, {r.ci[1]:+.1f}] | {r.higher} / {r.lower} | {r.p_value:.3f} | "
              f"{hp:.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
