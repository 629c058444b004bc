"""Paired comparisons over shared seeds, and Holm's correction."""

import numpy as np
import pytest

from rl.stats import holm, paired, per_run


def test_per_run_rates_and_reward():
    outcomes = [("success", 2000.0), ("collision", -500.0), ("failure", 0.0), ("success", 2000.0)]
    recs = [{"outcome": o, "reward": r} for o, r in outcomes]
    got = per_run(recs, 4)
    assert got == {"success": 50.0, "collision": 25.0, "failure": 25.0, "reward": 875.0}
    assert per_run(recs, 2)["success"] == 50.0


def test_paired_difference_ci_and_test():
    a = {s: {"success": 10.0 * s} for s in range(8)}
    b = {s: {"success": 10.0 * s + 5.0 + (s % 2)} for s in range(8)}
    b[99] = {"success": 0.0}  # not shared: left out
    r = paired(a, b, "success")
    assert r.n == 8 and r.higher == 8 and r.lower == 0
    assert r.diff == pytest.approx(5.5) and r.ci[0] <= 5.5 <= r.ci[1]
    assert r.p_value < 0.01
    same = paired(a, a, "success")
    assert same.diff == 0.0 and same.p_value == 1.0
    with pytest.raises(ValueError, match="share no seed"):
        paired(a, {100: {"success": 1.0}}, "success")


def test_holm_is_the_step_down_adjustment():
    p = [0.01, 0.04, 0.03, 0.5]
    np.testing.assert_allclose(holm(p), [0.04, 0.09, 0.09, 0.5])


def test_rows_from_two_results_directories_pair_by_seed(tmp_path):
    import shutil
    from pathlib import Path

    from rl.stats import compare_rows

    data = Path(__file__).parent / "data" / "results"
    shutil.copytree(data, tmp_path / "b")
    same = compare_rows(data, "SSA+RL", "SSA+RL", episodes=3, out_b=tmp_path / "b")
    assert all(r.diff == 0 and r.p_value == 1.0 and r.n >= 1 for r in same)


def test_iqm_is_the_mean_of_the_middle_half():
    from rl.stats import iqm

    assert iqm(np.arange(8.0)) == pytest.approx(3.5)  # mean of 2, 3, 4, 5
    assert iqm(np.array([0.0, 1.0, 1.0, 100.0])) == pytest.approx(1.0)  # the outlier is cut
    np.testing.assert_allclose(iqm(np.array([np.arange(8.0), np.zeros(8)])), [3.5, 0.0])


def test_probability_of_improvement_counts_pairs_and_ties_half():
    from scipy.stats import mannwhitneyu

    from rl.stats import improvement

    # 1>0; 2>0, 2=2; 3>0, 3>2: 4.5 of 9 pairs
    assert improvement([1, 2, 3], [0, 2, 5]) == pytest.approx(4.5 / 9)
    assert improvement([5, 6], [1, 2]) == 1.0 and improvement([1, 2], [5, 6]) == 0.0
    rng = np.random.default_rng(3)
    x, y = rng.integers(0, 5, 12), rng.integers(0, 5, 9)
    u = mannwhitneyu(x, y).statistic  # rliable's definition: U / (n m)
    assert improvement(x, y) == pytest.approx(u / (12 * 9))


def test_aggregate_follows_the_claimed_direction_over_shared_seeds():
    from rl.stats import aggregate

    a = {s: {"collision": 40.0 + s} for s in range(10)}
    b = {s: {"collision": float(s % 2)} for s in range(10)}
    b[99] = {"collision": 100.0}  # not shared: left out
    lower = aggregate(a, b, "collision", -1, resamples=500)
    assert lower.n == 10 and lower.improvement == 1.0
    assert lower.iqm_a == pytest.approx(44.5) and lower.ci_a[0] <= 44.5 <= lower.ci_a[1]
    assert lower.ci_improvement == (1.0, 1.0)
    higher = aggregate(a, b, "collision", +1, resamples=500)
    assert higher.improvement == 0.0 and higher.iqm_b == lower.iqm_b
    same = aggregate(a, a, "collision", +1, resamples=2000)
    assert same.improvement == 0.5 and same.ci_improvement[0] < 0.5 < same.ci_improvement[1]
    with pytest.raises(ValueError, match="sign must be"):
        aggregate(a, b, "collision", 0)
    with pytest.raises(ValueError, match="share no seed"):
        aggregate(a, {100: {"collision": 1.0}}, "collision", -1)


def test_two_sweeps_pair_every_run_by_row_and_seed(tmp_path, capsys):
    import json
    import shutil
    from pathlib import Path

    from rl.stats import compare_sweeps, main

    data = Path(__file__).parent / "data" / "results"
    shutil.copytree(data, tmp_path / "a")
    shutil.copytree(data, tmp_path / "b")
    (tmp_path / "b" / "records" / "ssa-rl" / "seed0.jsonl").unlink()  # only in a: left out
    changed = tmp_path / "b" / "records" / "rl" / "seed0.jsonl"
    lines = changed.read_text().splitlines()
    for i in (1, 2, 3):  # the first three episodes of one run now reach the goal
        lines[i] = json.dumps(dict(json.loads(lines[i]), outcome="success"))
    changed.write_text("\n".join(lines) + "\n")
    rows, names = compare_sweeps(tmp_path / "a", tmp_path / "b", episodes=3)
    assert names == ["RL", "SSA+RL"]
    success = next(r for r in rows if r.metric == "success")
    assert success.n == 5 and success.higher == 1 and success.lower == 0
    assert next(r for r in rows if r.metric == "reward").diff == 0  # reward kept as it was
    main([str(tmp_path / "a"), "--every-row", "--out-b", str(tmp_path / "b"), "--episodes", "3"])
    assert "paired by row and seed (5 runs of 2 rows: RL, SSA+RL;" in capsys.readouterr().out
    for bad in (["--every-row"], ["RL", "RL", "--every-row", "--out-b", str(tmp_path / "b")]):
        with pytest.raises(SystemExit) as exc:
            main([str(tmp_path / "a"), *bad])
        assert exc.value.code == 2


def test_power_matches_the_paired_t_tests_on_normal_differences():
    """On normal differences the signed-rank test is nearly as powerful as the t test
    (asymptotic relative efficiency 0.955), so the bootstrap power must sit at the
    noncentral t's; it grows with the seeds, and a null effect is found at alpha / 2 in
    one direction."""
    from scipy import stats

    from rl.stats import power

    d = np.random.default_rng(1).normal(0.0, 1.0, 400)
    for effect, n in ((0.5, 20), (0.5, 40), (0.8, 20)):
        nc = effect / d.std() * np.sqrt(n)
        t_power = 1 - stats.nct.cdf(stats.t.ppf(0.975, n - 1), n - 1, nc)
        assert power(d, effect, n) == pytest.approx(t_power, abs=0.04)
    assert power(d, 0.5, 40) > power(d, 0.5, 20) > power(d, 0.5, 20, alpha=0.005)
    assert power(d, -0.8, 20) == pytest.approx(power(d, 0.8, 20), abs=0.04)  # either way
    assert power(d, 1e-9, 30) < 0.05
    with pytest.raises(ValueError, match="effect != 0"):
        power(d, 0.0, 20)
    with pytest.raises(ValueError, match="at least two"):
        power(d[:1], 1.0, 20)


def test_power_keeps_the_shape_of_bimodal_differences():
    """Success rates part by seed (a run finds the goal early or hardly ever), so the
    differences are bimodal; shifted to a mean of +20, differences of -100 or +100 become
    -80 or +120, and a sample of 20 is decided by how many of each it draws (binomial):
    the bootstrap's power must be that exact sum, and far from a normal's of the same
    spread."""
    from scipy import stats

    from rl.stats import power

    def found(k: int) -> bool:  # k draws of +120 among 20
        d = np.array([120.0] * k + [-80.0] * (20 - k))
        p = stats.wilcoxon(d, zero_method="wilcox", method="asymptotic").pvalue
        return bool(p < 0.05 and d.mean() > 0)

    exact = sum(stats.binom.pmf(k, 20, 0.5) for k in range(21) if found(k))
    bimodal = np.array([-100.0, 100.0] * 10)
    assert power(bimodal, 20.0, 20, resamples=20_000) == pytest.approx(exact, abs=0.015)
    normal = np.random.default_rng(2).normal(0.0, 100.0, 400)
    assert abs(power(normal, 20.0, 20) - exact) > 0.1
