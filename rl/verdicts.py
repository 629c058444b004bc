"""The paper's hypotheses judged by paired tests, and Table II as time-to-event data.

Each hypothesis H1-H5 is a set of paired comparisons of two table rows on one Table I
metric (runs of two variants with the same seed share the seed's initial actor and
environment stream, so the difference per seed is the comparison; :mod:`rl.stats`):
the mean difference with a paired bootstrap interval, Wilcoxon's signed-rank test, and
Holm's correction over every comparison of every hypothesis together (and beside them
rliable's interquartile means and probabilities of improvement, :func:`rl.stats.aggregate`).
A comparison *supports* its claim when its Holm-adjusted p is below 0.05 and its
difference has the claimed sign, *contradicts* it when significant the other way, and
*shows nothing* otherwise; a hypothesis (the conjunction of its comparisons) is supported
when all of them are, contradicted when one is, and "not shown" otherwise, saying how many
support it where some do. Beside
each comparison, the test's power to find the paper's difference (:func:`power_table`):
"shows nothing" with high power says the paper's effect is not there, with low power
that the seeds cannot tell.

Table II: a run's "episodes to the threshold" is an event time, censored at the cap when
the run did not reach it (or at its last episode while it is still running). Per
variant: the Kaplan-Meier curve, its median with a 95% interval (``scipy.stats.ecdf``),
and the log-rank test between the variants a hypothesis compares (``scipy.stats.logrank``).

    python -m rl.verdicts OUT [--episodes 50] [--cap 300] [--efficiency-seeds 0-9] [--plot]
"""

from __future__ import annotations

import argparse
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .config import StopRule, threshold_episode
from .stats import Paired, aggregate, finished, holm, paired, power, shared
from .variants import CPO_MAIN, VARIANTS

ALPHA = 0.05
PAPER_COLUMNS = ("success", "failure", "collision", "reward")
"""The order of the paper's numbers in ``rl.tables.PAPER_TABLE1`` and ``PAPER_TABLE3``."""
PLANNED_SEEDS = 30
"""Tables I and III's seeds in the final sweeps (results/*/sweep.sh)."""
FIRST_UPDATE_STEPS = 1024
"""A run's first TD3 update comes after its 1024th transition: an episode over by then
was decided by the initial actor and the noise alone."""


@dataclass(frozen=True)
class Hypothesis:
    name: str
    claim: str
    comparisons: tuple[tuple[str, str, str, int], ...]
    """(row a, row b, metric, claimed sign of b - a)."""
    survival: tuple[tuple[str, str], ...] = ()
    """Pairs (a, b) whose Table II curves the claim compares (b is claimed faster)."""


HYPOTHESES = (
    Hypothesis("H1", "SSA+RL collides less than RL", (("RL", "SSA+RL", "collision", -1),)),
    Hypothesis(
        "H2",
        "adapted SSA succeeds more than vanilla SSA",
        (("SSA+RL", "Adapted SSA+RL", "success", +1),),
        (("SSA+RL", "Adapted SSA+RL"),),
    ),
    Hypothesis(
        "H3",
        "exploration helps under SSA and harms safety without it",
        (
            ("SSA+RL", "PSN+SSA+RL", "success", +1),
            ("SSA+RL", "RND+SSA+RL", "success", +1),
            ("RL", "PSN+RL", "collision", +1),
            ("RL", "RND+RL", "collision", +1),
        ),
        (("SSA+RL", "PSN+SSA+RL"), ("SSA+RL", "RND+SSA+RL")),
    ),
    Hypothesis(
        "H4",
        "learning from SSA's demonstrations is the most efficient and the safest",
        (
            ("SSA+RL", "LfD+SSA+RL", "success", +1),
            ("SSA+RL", "LfD+SSA+RL", "collision", -1),
        ),
        (("SSA+RL", "LfD+SSA+RL"),),
    ),
    Hypothesis(
        "H5",
        "SSA+RL is the safest of the safe RL methods",
        tuple(
            (b, "SSA+RL", "collision", -1)
            for b in (
                "Probabilistic Shields+RL",
                "CBF+RL",
                "CBF+Safety Index phi+RL",
                CPO_MAIN,
                "CPO",
            )
        ),
    ),
)


@dataclass(frozen=True)
class Judged:
    hypothesis: str
    row_a: str
    row_b: str
    sign: int
    result: Paired
    holm_p: float

    @property
    def outcome(self) -> str:
        if self.holm_p >= ALPHA or self.result.diff == 0:
            return "shows nothing"
        return "supports" if np.sign(self.result.diff) == self.sign else "contradicts"


Runs = dict[str, list[tuple[int, list[dict[str, Any]]]]]
Table = dict[str, dict[int, dict[str, float]]]


def per_row(runs: Runs, episodes: int) -> Table:
    """Each row's finished runs by seed: their Table I numbers over ``episodes``."""
    return {name: finished(seeds, episodes) for name, seeds in runs.items()}


def judge(runs: Runs, episodes: int = 50) -> list[Judged]:
    """Every comparison of every hypothesis whose two rows have runs, Holm-corrected."""
    return _judge(per_row(runs, episodes))


def _judge(table: Table) -> list[Judged]:
    todo = []
    for h in HYPOTHESES:
        for a, b, metric, sign in h.comparisons:
            if table.get(a) and table.get(b) and set(table[a]) & set(table[b]):
                todo.append((h.name, a, b, sign, paired(table[a], table[b], metric)))
    adjusted = holm([t[-1].p_value for t in todo]) if todo else []
    return [Judged(*t, p) for t, p in zip(todo, adjusted, strict=True)]


def verdict(name: str, judged: list[Judged]) -> str:
    """The hypothesis's verdict from its comparisons that have runs (and how many of its
    comparisons those are, when not all)."""
    mine = [j.outcome for j in judged if j.hypothesis == name]
    if not mine:
        return "not tested (no runs)"
    if "contradicts" in mine:
        text = "contradicted"
    elif all(o == "supports" for o in mine):
        text = "supported"
    else:  # a hypothesis is the conjunction of its comparisons: some is not shown
        k = mine.count("supports")
        text = (
            f"not shown ({k} of its {len(mine)} comparisons support it, the others show nothing)"
            if k
            else "not shown"
        )
    total = len(next(h for h in HYPOTHESES if h.name == name).comparisons)
    return (
        text if len(mine) == total else f"{text} ({len(mine)} of its {total} comparisons have runs)"
    )


def aggregates_table(judged: list[Judged], table: Table) -> list[str]:
    """rliable's measures (:func:`rl.stats.aggregate`) for the same comparisons, as
    markdown lines: robust to a few outlying seeds, and blind to the pairing."""
    lines = [
        "The same comparisons in rliable's measures (Agarwal et al. 2021; computed with "
        "scipy): each row's interquartile mean over the same seeds, and the probability "
        "that a run of b differs from a run of a the way the claim says (ties count "
        "half; 0.5 is no difference), with 95% percentile bootstrap intervals that "
        "resample each row's runs on their own.",
        "",
        "| hypothesis | a | b | metric | n | IQM a [95% CI] | IQM b [95% CI] "
        "| P(b beats a as claimed) [95% CI] |",
        "|" + " --- |" * 8,
    ]
    for j in judged:
        g = aggregate(table[j.row_a], table[j.row_b], j.result.metric, j.sign)
        lines.append(
            f"| {j.hypothesis} | {j.row_a} | {j.row_b} | {g.metric} | {g.n} "
            f"| {g.iqm_a:.1f} [{g.ci_a[0]:.1f}, {g.ci_a[1]:.1f}] "
            f"| {g.iqm_b:.1f} [{g.ci_b[0]:.1f}, {g.ci_b[1]:.1f}] "
            f"| {g.improvement:.2f} [{g.ci_improvement[0]:.2f}, {g.ci_improvement[1]:.2f}] |"
        )
    return lines


def _paper(row: str, metric: str) -> float | None:
    """The paper's value of ``metric`` for a table row (its Table I or III), if it has one."""
    from .tables import PAPER_TABLE1, PAPER_TABLE3

    values = {**PAPER_TABLE3, **PAPER_TABLE1}.get(row.split(" (")[0])
    return None if values is None else values[PAPER_COLUMNS.index(metric)]


def power_table(judged: list[Judged], table: Table, planned: int = PLANNED_SEEDS) -> list[str]:
    """What the seeds can show: for each comparison, the paper's difference and the
    power of the paired test to find it (:func:`rl.stats.power`, the observed differences'
    spread) with the seeds there are and with ``planned`` seeds, at alpha and at Holm's
    strictest step, alpha over the number of comparisons: a comparison that "shows
    nothing" where that power is high says the paper's effect is not there."""
    m = len(judged)
    lines = [
        f"What the seeds can show: the power of each paired test to find the paper's "
        f"difference (a bootstrap of the observed differences shifted to it, "
        f"`rl.stats.power`), with the seeds there are and with {planned}, at alpha "
        f"{ALPHA} (a test alone) / {ALPHA}/{m} (Holm's strictest step, which the smallest "
        "p must pass).",
        "",
        f"| hypothesis | a | b | metric | paper's b - a | n | power, n seeds | power, "
        f"{planned} seeds |",
        "|" + " --- |" * 8,
    ]
    for j in judged:
        pa, pb = _paper(j.row_a, j.result.metric), _paper(j.row_b, j.result.metric)
        x, y = shared(table[j.row_a], table[j.row_b], j.result.metric)
        if pa is None or pb is None or pa == pb:
            effect, cells = "-", ["-", "-"]
        else:
            eff = pb - pa
            against = " (against the claim)" if np.sign(eff) != j.sign else ""
            effect = f"{eff:+.1f}{against}"
            cells = [
                " / ".join(f"{power(y - x, eff, n, alpha):.2f}" for alpha in (ALPHA, ALPHA / m))
                for n in (len(x), planned)
            ]
        lines.append(
            f"| {j.hypothesis} | {j.row_a} | {j.row_b} | {j.result.metric} | {effect} "
            f"| {len(x)} | {cells[0]} | {cells[1]} |"
        )
    return lines


# -- Table II as survival data ------------------------------------------------------------
def event_times(
    runs: list[tuple[int, list[dict[str, Any]]]], cap: int, seeds: Collection[int] | None
) -> tuple[list[int], list[int]]:
    """(episodes to the threshold of the runs that reached it, censoring times of the
    others: the cap, or the episodes so far of a run still short of it)."""
    rule = StopRule(until_threshold=True, max_episodes=cap)
    reached, censored = [], []
    for seed, recs in runs:
        if seeds is not None and seed not in seeds:
            continue
        n = threshold_episode([r["reward"] for r in recs], rule)
        if n is not None and n <= cap:
            reached.append(n)
        else:
            censored.append(min(len(recs), cap))
    return reached, censored


def km_median(reached: list[int], censored: list[int]) -> tuple[float, float, float]:
    """The Kaplan-Meier median of episodes to the threshold and its 95% interval
    (inf where the curve never falls to one half). Where the estimate reaches 0,
    Greenwood's variance and so the band are undefined: there the band's lower side is
    the estimate, which it never exceeds, and its upper side 1, so the interval only
    widens and always holds the median."""
    import warnings

    from scipy.stats import CensoredData, ecdf

    sf = ecdf(CensoredData(uncensored=reached, right=censored)).sf
    with warnings.catch_warnings():  # undefined at the last observations: reported as inf
        warnings.simplefilter("ignore", RuntimeWarning)
        band = sf.confidence_interval(0.95)
    times = sf.quantiles

    def first_below(values: np.ndarray) -> float:
        hit = np.flatnonzero(values <= 0.5)
        return float(times[hit[0]]) if hit.size else float("inf")

    est = sf.probabilities
    low = np.where(np.isnan(band.low.probabilities), est, band.low.probabilities)
    high = np.where(np.isnan(band.high.probabilities), 1.0, band.high.probabilities)
    return first_below(est), first_below(low), first_below(high)  # low crosses first


def logrank_p(a: tuple[list[int], list[int]], b: tuple[list[int], list[int]]) -> float:
    """Two-sided log-rank p-value of two variants' times to the threshold."""
    from scipy.stats import CensoredData, logrank

    if not a[0] and not b[0]:
        return 1.0  # no event on either side: nothing to compare
    x = CensoredData(uncensored=a[0], right=a[1])
    y = CensoredData(uncensored=b[0], right=b[1])
    return float(logrank(x, y).pvalue)


def early_successes(runs: list[tuple[int, list[dict[str, Any]]]], episodes: int) -> tuple[int, int]:
    """(successes in episodes over before the first update, successes in all first
    ``episodes`` episodes), summed over the variant's runs."""
    before = total = 0
    for _, recs in runs:
        for r in recs[:episodes]:
            if r["outcome"] == "success":
                total += 1
                before += r["total_steps"] <= FIRST_UPDATE_STEPS
    return before, total


def report(
    out: Path,
    episodes: int = 50,
    cap: int = 300,
    seeds: Collection[int] | None = None,
    efficiency_out: Path | None = None,
) -> str:
    """The results page's verdicts section, in markdown; Table II's runs from
    ``efficiency_out`` where they are a sweep of their own (default: ``out``'s)."""
    from .tables import _order, load_runs

    runs = load_runs(out)
    eff = runs if efficiency_out is None else load_runs(efficiency_out)
    table = per_row(runs, episodes)
    judged = _judge(table)
    lines = [
        f"Paired by seed over the first {episodes} episodes; Holm over all "
        f"{len(judged)} comparisons; alpha {ALPHA}.\n",
        "| hypothesis | a | b | metric | n | a | b | b - a [95% CI] | b>a / b<a | p | Holm p "
        "| this comparison |",
        "|" + " --- |" * 12,
    ]
    for j in judged:
        r = j.result
        lines.append(
            f"| {j.hypothesis} | {j.row_a} | {j.row_b} | {r.metric} | {r.n} | {r.mean_a:.1f} "
            f"| {r.mean_b:.1f} | {r.diff:+.1f} [{r.ci[0]:+.1f}, {r.ci[1]:+.1f}] | {r.higher} / "
            f"{r.lower} | {r.p_value:.3g} | {j.holm_p:.3g} | {j.outcome} |"
        )
    lines.append("")
    for h in HYPOTHESES:
        lines.append(f"- **{h.name} ({h.claim}): {verdict(h.name, judged)}.**")
    if judged:
        lines += ["", *aggregates_table(judged, table), "", *power_table(judged, table)]
    lines += [
        "",
        f"Table II as time to the threshold (cap {cap}; a run that has not reached it is "
        "censored at the cap, or at its last episode while it is still short of the cap):",
        "",
    ]
    lines += [
        "| variant | runs | reached | KM median [95% CI] | successes before the first update "
        f"/ all successes (first {episodes}) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    # Table I's variants: their Table II runs (eff's), and the early successes of their
    # Table I runs, which count even before Table II has a run of its own
    rows = [n for n in _order(list({**runs, **eff})) if n.split(" (")[0] in VARIANTS]
    times = {}
    for name in rows:
        reached, censored = event_times(eff.get(name, []), cap, seeds)
        before, total = early_successes(runs.get(name, []), episodes)
        if reached or censored:
            times[name] = reached, censored
            med, lo, hi = km_median(reached, censored) if reached else (np.inf,) * 3
            km = f"{_ep(med)} [{_ep(lo)}, {_ep(hi)}]"
        elif name not in runs:  # neither Table II runs (of these seeds) nor Table I runs
            continue
        else:
            km = "-"
        lines.append(
            f"| {name} | {len(reached) + len(censored)} | {len(reached)} | {km} "
            f"| {before} / {total} |"
        )
    tests = [
        (hyp.name, a, b) for hyp in HYPOTHESES for a, b in hyp.survival if a in times and b in times
    ]
    if tests:
        lines += ["", "| hypothesis | a | b | log-rank p |", "| --- | --- | --- | ---: |"]
        for name, a, b in tests:
            lines.append(f"| {name} | {a} | {b} | {logrank_p(times[a], times[b]):.3g} |")
    return "\n".join(lines) + "\n"


def _ep(value: float) -> str:
    return "not reached" if not np.isfinite(value) else f"{value:.0f}"


def plot_survival(
    out: Path,
    cap: int = 300,
    seeds: Collection[int] | None = None,
    efficiency_out: Path | None = None,
) -> Path:
    """Kaplan-Meier curves of the share of runs not yet at the threshold, per variant,
    drawn into ``out`` from the runs in ``efficiency_out`` (default: ``out``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import CensoredData, ecdf

    from .tables import _order, load_runs

    runs = load_runs(out if efficiency_out is None else efficiency_out)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name in [n for n in _order(list(runs)) if n.split(" (")[0] in VARIANTS]:
        reached, censored = event_times(runs[name], cap, seeds)
        if not reached:
            continue
        sf = ecdf(CensoredData(uncensored=reached, right=censored)).sf
        x = np.concatenate([[0], sf.quantiles, [cap]])
        y = np.concatenate([[1.0], sf.probabilities, [sf.probabilities[-1]]])
        ax.step(x, y, where="post", label=f"{name} ({len(reached)}/{len(reached) + len(censored)})")
    ax.set_xlabel("training episodes")
    ax.set_ylabel("share of runs below the threshold")
    ax.set_title(f"Episodes to a last-20 mean reward of 1900 (Kaplan-Meier, censored at {cap})")
    ax.set_ylim(0, 1.02)
    if ax.lines:
        ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    path = out / "table2_survival.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    from .experiments import parse_seeds

    parser = argparse.ArgumentParser(
        prog="python -m rl.verdicts", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("out", type=Path, help="results directory (records under OUT/records)")
    parser.add_argument("--episodes", type=int, default=50, help="Table I's episodes (50)")
    parser.add_argument("--cap", type=int, default=300, help="Table II's cap (300)")
    parser.add_argument(
        "--efficiency-seeds", type=parse_seeds, default=None, metavar="SEEDS",
        help="the seeds of Table II's runs, e.g. 0-9 (default: every seed recorded)",
    )  # fmt: skip
    parser.add_argument(
        "--efficiency-out", type=Path, default=None, metavar="DIR",
        help="Table II's runs are under DIR/records, a sweep of their own (default: OUT's)",
    )  # fmt: skip
    parser.add_argument("--plot", action="store_true", help="also draw OUT/table2_survival.png")
    args = parser.parse_args(argv)
    eff = args.efficiency_seeds, args.efficiency_out
    print(report(args.out, args.episodes, args.cap, *eff))
    if args.plot:
        print(f"wrote {plot_survival(args.out, args.cap, *eff)}")


if __name__ == "__main__":
    main()
