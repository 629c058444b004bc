"""The hypotheses' paired verdicts and Table II as survival data."""

from pathlib import Path

import numpy as np
import pytest

from rl.verdicts import (
    early_successes,
    event_times,
    judge,
    km_median,
    logrank_p,
    per_row,
    plot_survival,
    power_table,
    report,
    verdict,
)

DATA = Path(__file__).parent / "data" / "results"


def run_of(outcomes, steps=100):
    recs, total = [], 0
    for i, o in enumerate(outcomes):
        total += steps
        reward = {"success": 2000.0, "collision": -500.0, "failure": 0.0}[o]
        recs.append({"episode": i, "outcome": o, "reward": reward, "total_steps": total})
    return recs


def test_h1_is_supported_when_every_seed_collides_less_with_the_filter():
    runs = {
        "RL": [(s, run_of(["collision"] * (5 + s % 3) + ["failure"] * 5)) for s in range(10)],
        "SSA+RL": [(s, run_of(["failure"] * 10)) for s in range(10)],
    }
    judged = judge(runs, episodes=10)
    assert [(j.hypothesis, j.result.metric) for j in judged] == [("H1", "collision")]
    assert judged[0].result.lower == 10 and judged[0].outcome == "supports"
    assert verdict("H1", judged) == "supported"
    assert verdict("H2", judged) == "not tested (no runs)"


def test_a_significant_difference_the_wrong_way_contradicts():
    runs = {
        "SSA+RL": [(s, run_of(["success"] * 8 + ["failure"] * 2)) for s in range(10)],
        "Adapted SSA+RL": [(s, run_of(["failure"] * 10)) for s in range(10)],
    }
    judged = judge(runs, episodes=10)
    assert judged[0].outcome == "contradicts" and verdict("H2", judged) == "contradicted"


def test_holm_counts_every_comparison_of_the_family():
    same = [(s, run_of(["success", "failure"] * 5)) for s in range(10)]
    runs = {"RL": same, "SSA+RL": same, "PSN+RL": same, "RND+RL": same}
    judged = judge(runs, episodes=10)
    assert len(judged) == 3  # H1, and H3's two comparisons without a filter
    assert all(j.outcome == "shows nothing" and j.holm_p == 1.0 for j in judged)


def test_kaplan_meier_median_and_censoring():
    assert km_median([10, 20, 30], [])[0] == 20
    assert km_median([10], [300, 300, 300])[0] == np.inf  # never falls to one half
    # the band is undefined where the estimate reaches 0 (one run, or the last of all):
    # the interval widens there and still holds the median, never lies above it
    assert km_median([44], []) == (44, 44, np.inf)
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 12))
        times = rng.integers(1, 300, size=n)
        cut = rng.random(n) < 0.3
        reached = [int(t) for t in times[~cut]] or [300]
        med, lo, hi = km_median(reached, [int(t) for t in times[cut]])
        assert lo <= med <= hi
    runs = [
        (0, run_of(["success"] * 25)),
        (1, run_of(["failure"] * 40)),
        (2, run_of(["failure"] * 5)),
    ]
    reached, censored = event_times(runs, cap=30, seeds=None)
    assert reached == [20] and censored == [30, 5]  # capped; still running at 5
    assert event_times(runs, cap=30, seeds={1}) == ([], [30])
    assert logrank_p(([10, 12, 14], []), ([10, 12, 14], [])) == pytest.approx(1.0)
    assert logrank_p(([5] * 8, []), ([], [100] * 8)) < 0.001


def test_successes_before_the_first_update_are_counted():
    recs = run_of(["success"] * 20, steps=300)  # 3 episodes end by step 1024
    assert early_successes([(0, recs)], episodes=10) == (3, 10)


def test_report_and_plot_from_records(tmp_path):
    text = report(DATA, episodes=3, cap=5)
    assert "| hypothesis | a | b | metric |" in text and "KM median" in text
    assert "**H1 (SSA+RL collides less than RL):" in text
    assert "| IQM a [95% CI] | IQM b [95% CI] | P(b beats a as claimed) [95% CI] |" in text
    import shutil

    shutil.copytree(DATA, tmp_path / "r")
    assert plot_survival(tmp_path / "r", cap=5).exists()


def _survival_rows(text):
    """variant -> its line of the report's Table II (and log-rank) section."""
    lines = text.split("KM median")[1].splitlines()
    return {ln.split(" | ")[0][2:]: ln for ln in lines if ln.startswith("| ") and "---" not in ln}


def test_table_two_verdicts_from_a_sweep_of_its_own(tmp_path):
    """With efficiency_out, the survival rows and curves count that directory's runs (here
    SSA+RL's seed 0 alone), the early successes still Table I's runs, also for the rows
    that have no Table II run yet (RL here)."""
    import shutil

    eff = tmp_path / "eff"
    (eff / "records" / "ssa-rl").mkdir(parents=True)
    shutil.copy(DATA / "records" / "ssa-rl" / "seed0.jsonl", eff / "records" / "ssa-rl")
    both = _survival_rows(report(DATA, episodes=3, cap=5))
    own = _survival_rows(report(DATA, episodes=3, cap=5, efficiency_out=eff))
    assert set(both) >= {"RL", "SSA+RL"} and set(own) == set(both)
    assert own["SSA+RL"].split(" | ")[1] == "1" and both["SSA+RL"].split(" | ")[1] == "3"
    assert own["RL"].split(" | ")[1:4] == ["0", "0", "-"] != both["RL"].split(" | ")[1:4]
    for row in ("SSA+RL", "RL"):  # early successes, from Table I's runs either way
        assert own[row].split(" | ")[-1] == both[row].split(" | ")[-1]
    shutil.copytree(DATA, tmp_path / "r")
    assert plot_survival(tmp_path / "r", cap=5, efficiency_out=eff).exists()


def test_a_hypothesis_with_untested_comparisons_says_so():
    runs = {
        "CPO": [(s, run_of(["collision"] * 5 + ["failure"] * 5)) for s in range(10)],
        "SSA+RL": [(s, run_of(["failure"] * 10)) for s in range(10)],
    }
    judged = judge(runs, episodes=10)
    assert verdict("H5", judged) == "supported (1 of its 5 comparisons have runs)"


def test_h5_judges_ssa_against_both_cpo_rows_the_reference_constants_first():
    from rl.tables import _order

    safe = [(s, run_of(["failure"] * 10)) for s in range(10)]
    crashing = [(s, run_of(["collision"] * (4 + s % 4) + ["failure"] * 6)) for s in range(10)]
    runs = {"SSA+RL": safe, "CPO": crashing, "CPO (omnisafe)": crashing}
    judged = judge(runs, episodes=10)
    assert [(j.hypothesis, j.row_a) for j in judged] == [("H5", "CPO (omnisafe)"), ("H5", "CPO")]
    assert all(j.outcome == "supports" for j in judged)
    assert verdict("H5", judged) == "supported (2 of its 5 comparisons have runs)"
    # Table III lists the reference library's constants as its main CPO row, ours second
    assert _order(["CPO", "SSA+RL", "CPO (omnisafe)", "CBF+RL"]) == [
        "SSA+RL", "CBF+RL", "CPO (omnisafe)", "CPO",
    ]  # fmt: skip


def test_power_of_finding_the_papers_differences():
    """Each comparison's line gives the paper's b - a (Table I: RL collides in 31.7%,
    SSA+RL in 0.8%, PSN+RL in 19.6%, against H3's claim) and the test's power to find it:
    near 1 where every seed differs by about that much, low where the seeds scatter."""
    runs = {
        "RL": [(s, run_of(["collision"] * (3 + s % 2) + ["failure"] * 7)) for s in range(20)],
        "SSA+RL": [(s, run_of(["failure"] * 10)) for s in range(20)],
        "PSN+RL": [
            (s, run_of(["collision"] * (s % 8) + ["failure"] * (10 - s % 8))) for s in range(20)
        ],  # fmt: skip
    }
    table = per_row(runs, 10)
    lines = power_table(judge(runs, episodes=10), table, planned=40)
    h1 = next(ln for ln in lines if ln.startswith("| H1 |"))
    h3 = next(ln for ln in lines if ln.startswith("| H3 | RL | PSN+RL |"))
    assert "| collision | -30.9 | 20 |" in h1 and "| power, 40 seeds |" in lines[2]

    def powers(line):  # (power with n seeds, with 40): each (alpha, alpha / m)
        cells = line.strip("| ").split(" | ")[6:8]
        return [[float(x) for x in cell.split(" / ")] for cell in cells]

    assert powers(h1)[0] == [1.0, 1.0]
    assert "| -12.1 (against the claim) | 20 |" in h3
    now, later = powers(h3)
    assert now[0] < later[0] < 0.9 and now[1] <= now[0]  # more seeds, more power; Holm less
    assert "What the seeds can show" in report(DATA, episodes=3, cap=5)


def test_a_hypothesis_some_of_whose_comparisons_show_nothing_is_not_shown():
    """H5 says SSA+RL is the safest: a conjunction. Beating two baselines but not the
    third is not "partly supported"; it is not shown, with the count."""
    from types import SimpleNamespace

    from rl.verdicts import Judged

    def one(b, p, diff):
        return Judged("H5", "x", b, -1, SimpleNamespace(diff=diff), p)

    judged = [one("CPO", 1e-4, -40.0), one("CBF+RL", 0.03, -1.3), one("Shield", 0.7, 0.2)]
    assert verdict("H5", judged) == (
        "not shown (2 of its 3 comparisons support it, the others show nothing) "
        "(3 of its 5 comparisons have runs)"
    )
    assert verdict("H5", [one("Shield", 0.7, 0.2)]).startswith("not shown (1 of its 5")
