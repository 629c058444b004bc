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
