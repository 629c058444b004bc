"""What looking ahead changed: per table row, the episodes that reached a state where the
one-step filter had no safe control, the collisions, the interventions and the predictive
filter's plans, and the success paired by seed against the rows it is compared with.

    python -m rl.lookahead results/predictive --baseline results/final-bf16 [--episodes 50]

A run counts over its first ``--episodes`` episodes; a row's paired tests use only its
runs that have them all (Wilcoxon's signed-rank test over the seeds both rows finished).
The one-step filter's infeasible steps are a predictive run's ``one_step_infeasible_steps``
and a one-step run's own ``infeasible_steps``.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

from .stats import finished, paired
from .tables import load_runs

COMPARED = (("SSA+RL", "Predictive SSA+RL"), ("SSA+RL (range 0.3)", "Predictive SSA+RL"),
            ("LfD+SSA+RL", "LfD+Predictive SSA+RL"))  # fmt: skip
"""(baseline row, predictive row) pairs whose success is tested."""


def one_step_infeasible(record: dict[str, Any]) -> int:
    """Steps of an episode where the one-step filter had no safe control."""
    return int(record.get("one_step_infeasible_steps", record.get("infeasible_steps", 0)))


def row_counts(runs: list[tuple[int, list[dict[str, Any]]]], episodes: int) -> dict[str, Any]:
    """One row's counts over its runs' first ``episodes`` episodes."""
    eps = [r for _, records in runs for r in records[:episodes]]
    plans: Counter[str] = Counter()
    for r in eps:
        plans.update(r.get("plans", {}))
    steps = sum(r["steps"] for r in eps)
    return {
        "runs": len(runs),
        "complete": sum(len(records) >= episodes for _, records in runs),
        "episodes": len(eps),
        "infeasible_episodes": sum(one_step_infeasible(r) > 0 for r in eps),
        "collisions": sum(r["outcome"] == "collision" for r in eps),
        "success": 100.0 * sum(r["outcome"] == "success" for r in eps) / max(len(eps), 1),
        "interventions": sum(r["interventions"] for r in eps) / max(steps, 1),
        "plans": dict(plans),
    }


def report(out: Path, baseline: Path | None, episodes: int = 50) -> str:
    """The Markdown table and the paired tests (see the module docstring)."""
    runs = dict(load_runs(out))
    if baseline is not None:
        for name, rows in load_runs(baseline).items():
            if name in {a for a, _ in COMPARED} and name not in runs:
                runs[name] = rows
    lines = [
        f"First {episodes} episodes of each run; `{out}`"
        + (f", the one-step rows of `{baseline}`" if baseline else ""),
        "",
        "| row | runs (complete) | episodes | with a state without a safe control | "
        "collisions | success % | interventions per step | plans (kept / modified / "
        "backup / none) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for name in sorted(runs):
        c = row_counts(runs[name], episodes)
        p = c["plans"]
        plans = " / ".join(str(p.get(k, 0)) for k in ("kept", "modified", "backup", "none"))
        share = 100.0 * c["infeasible_episodes"] / max(c["episodes"], 1)
        lines.append(
            f"| {name} | {c['runs']} ({c['complete']}) | {c['episodes']} | "
            f"{c['infeasible_episodes']} ({share:.1f}%) | {c['collisions']} | "
            f"{c['success']:.1f} | {c['interventions']:.3f} | {plans if p else '-'} |"
        )
    lines += [
        "",
        "| success, paired by seed | seeds | a | b | b - a [95% CI] | b > a / b < a | Wilcoxon p |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for a, b in COMPARED:
        if a not in runs or b not in runs:
            continue
        fa, fb = finished(runs[a], episodes), finished(runs[b], episodes)
        if not set(fa) & set(fb):
            lines.append(f"| {b} minus {a} | 0 | | | | | |")
            continue
        r = paired(fa, fb, "success")
        lines.append(
            f"| {b} minus {a} | {r.n} | {r.mean_a:.1f} | {r.mean_b:.1f} | {r.diff:+.1f} "
            f"[{r.ci[0]:+.1f}, {r.ci[1]:+.1f}] | {r.higher} / {r.lower} | {r.p_value:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m rl.lookahead", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("out", type=Path, help="results directory (records under OUT/records)")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="where the one-step rows (SSA+RL, LfD+SSA+RL) come from when "
                        "OUT has none, e.g. results/final-bf16")  # fmt: skip
    parser.add_argument("--episodes", type=int, default=50, help="first episodes per run (50)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be positive")
    print(report(args.out, args.baseline, args.episodes))


if __name__ == "__main__":
    main()
