"""Smoke tests: each benchmark runs end to end on a tiny problem set (no timing checks)."""

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_filter_speed_runs(capsys):
    import filter_speed

    rows = filter_speed.main(n_problems=20, n_batch=64, repeats=2)
    assert len(rows) == 5
    # every method solved the same problems to the same controls (cvxopt to its tolerance)
    assert rows[0][3] < 1e-3 and all(r[3] < 1e-9 for r in rows[1:])
    assert "| safefilter compiled, batched (N = 64) |" in capsys.readouterr().out


def test_env_speed_runs(capsys):
    import env_speed

    rows = env_speed.main(steps=50, vector_steps=3)
    assert len(rows) == 6 and all(r[2] > 0 for r in rows)
    assert "ClusteredDynamicVectorEnv(1024)" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@pytest.mark.slow
def test_train_speed_runs(capsys):
    import train_speed

    rows = train_speed.main(steps=40, repeats=1, sizes=(2,))
    assert len(rows) >= 3 and all(r[1] > 0 for r in rows)
    out = capsys.readouterr().out
    assert "| population P=2, bfloat16 |" in out and "Share of the single run's step" in out
    assert "The single run's update: " in out and "MFLOP of matmuls" in out


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@pytest.mark.slow
def test_portable_update_runs(capsys, monkeypatch):
    import portable_update

    monkeypatch.setattr(portable_update, "WARMUP", 300)
    portable_update.main(members=2, updates=2)
    assert np.float64(5e-324) * np.float64(1.0) != 0.0  # the process's subnormals given back
    out = capsys.readouterr().out
    assert "float32 autograd on the same stack" in out
    rows = [line for line in out.splitlines() if line.startswith("| pf_")]
    steps = {"| pf_targets", "| pf_critic_grads", "| pf_actor_grads", "| pf_adam"}
    assert {r.split(" | ")[0] for r in rows} >= steps
    assert all(float(r.split(" | ")[2]) > 0 for r in rows if "_grads" in r)


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@pytest.mark.slow
def test_certify_speed_runs(capsys):
    import certify_speed

    rows = certify_speed.main(quick=True)
    assert len(rows) == 5
    # every way proves the claim; C evaluates the same boxes; the centred form needs fewer
    assert {r[2] for r in rows} == {"proved"}
    assert rows[0][3] == rows[1][3] > rows[2][3] == rows[3][3] > rows[4][3]
    assert "| + kinks, shares |" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_filter_scaling_runs(capsys):
    import filter_scaling

    rows = filter_scaling.main(n=30, limit=60.0, quick=True)
    assert [(r["controls"], r["K"]) for r in rows] == [(2, 4), (2, 8), (3, 4), (3, 8)]
    assert all(r["finished"] and r["done"] == 30 and r["median"] > 0 for r in rows)
    assert all(r["highs"] > 0 and r["steps"] > 0 for r in rows)
    assert all(r["old"]["done"] > 0 for r in rows) or not filter_scaling.baseline_available()
    assert "| controls | K | infeasible | median |" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_constraint_sets_speed_runs(capsys):
    import constraint_sets_speed

    med = constraint_sets_speed.main(problems=30, rounds=1)
    assert med["paper_single"] > 0 and med["box_batch"] > 0
    out = capsys.readouterr().out
    assert "| paper's SSA + 6-row box now |" in out


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_peer_cbf_agrees_with_cbfpy(capsys):
    import peer_cbf

    if not peer_cbf.cbfpy_available():
        assert peer_cbf.main(["--states", "5"]) == 0
        assert "pip install cbfpy" in capsys.readouterr().out
        pytest.skip("cbfpy is not installed (pip install cbfpy): the comparison is skipped")
    for name in ("joint limits", "point robot", "cruise control"):
        r = peer_cbf.compare(name, n=60, repeats=1)
        assert r["compared"] >= 30, r
        assert r["max_rel_diff"] <= 1e-8, r


def test_population_memory_runs(capsys):
    import population_memory

    out = population_memory.main(size=2, steps=2)
    assert out["peak_GiB"] >= out["buffers_GiB"] > 0.25  # two runs, four full buffers
    assert "the buffers take" in capsys.readouterr().out


@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
@pytest.mark.slow
def test_stacked_mlp_runs(capsys):  # (inductor itself triggers torch's jit deprecation)
    import stacked_mlp

    import rl.fused

    native_bf16_before = rl.fused.native_bf16
    rows = stacked_mlp.main(members=2, passes=2)
    native = rl.fused.native_bf16()  # without oneDNN bfloat16: torch's own bmm, a row more
    assert len(rows) == 5 + (not native) and all(ms > 0 < speed for _, ms, speed in rows)
    out = capsys.readouterr().out
    assert "| bfloat16, rl.fused (C glue) |" in out
    assert ("| bfloat16, rl.fused, torch's own bfloat16 bmm |" in out) is not native
    assert rl.fused.native_bf16 is native_bf16_before  # the benchmark puts it back


def test_omnisafe_cross_check_counts_outcomes_and_says_how_to_install(capsys, monkeypatch):
    import omnisafe_cpo

    assert omnisafe_cpo._seeds("0-2") == [0, 1, 2] and omnisafe_cpo._seeds("4,7") == [4, 7]
    runs = {0: ["collision", "success"], 1: ["failure", "cut"]}  # cut: OmniSafe's epoch end
    got = omnisafe_cpo.summary(runs)
    assert [got[o].mean for o in omnisafe_cpo.OUTCOMES] == [25.0, 50.0, 25.0]
    assert got["cut"].mean == 25.0
    eps = omnisafe_cpo.ours(0, 2, "omnisafe")  # our side runs here; OmniSafe's is optional
    assert len(eps) == 2 and set(eps) <= set(omnisafe_cpo.OUTCOMES)
    monkeypatch.setitem(sys.modules, "omnisafe", None)  # as if not installed
    with pytest.raises(SystemExit, match="omnisafe is not installed"):
        omnisafe_cpo.main([0], 1)
    assert "pip install --no-deps omnisafe==0.5.0" in capsys.readouterr().err


def test_libm_accuracy_is_within_the_widening(capsys):
    """Not a timing: the interval bounds are sound only if the functions they call are
    within TRANSCENDENTAL_ULPS of exact, here in NumPy and in the C library."""
    import libm_accuracy

    from verify.interval_ops import TRANSCENDENTAL_ULPS

    rows = libm_accuracy.main(n=300)
    assert len(rows) == 20 and all(0 < a <= TRANSCENDENTAL_ULPS and 0 < b <= TRANSCENDENTAL_ULPS
                                   for _, a, b in rows)  # fmt: skip
    assert "| erf |" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@pytest.mark.slow
def test_joint_witness_runs(capsys):
    import joint_witness

    rows = joint_witness.main(quick=True)
    assert [r[1] for r in rows] == ["certify", "joint, LP", "joint", "joint, LP", "joint"]
    # both witness ways decide the cruise pair; the same budget, the same claim, for the
    # one-row paper claim: the corners decide as much of it as the LP's witnesses
    assert rows[3][2] == rows[4][2] == "proved"
    share = [float(r[2].split("(")[1].split("%")[0]) for r in rows[:3]]
    assert share[2] >= share[1] > 0
    assert "| cruise: headway + minimum speed | joint |" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_predictive_speed_runs(capsys):
    import predictive_speed

    rows = predictive_speed.main(episodes=2, repeats=1, naive=10)
    assert len(rows) == 5 and all(r[1] > 0 for r in rows)
    out = capsys.readouterr().out
    assert "batch and single calls agree: True" in out and "| predictive, compiled |" in out


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
@pytest.mark.slow
def test_cli_speed_runs(capsys):
    import cli_speed

    rates = cli_speed.main(episodes=1, repeats=1, seeds=2, max_episode_steps=20)
    assert rates["single"] > 0 and rates["population"] > 0
    out = capsys.readouterr().out
    assert "--trainer single: 40 steps in" in out  # two runs of one 20-step episode
    assert "| population (P=2, the CPU's default precision) |" in out
