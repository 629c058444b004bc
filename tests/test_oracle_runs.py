"""The oracle on recorded runs (rl/oracle_runs.py): a run replays bit for bit, single and
population trainers alike, its collisions are queried from every horizon the episode is
long enough for, and a record that the replay does not match is refused."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from rl_helpers import tiny

from rl.config import StopRule
from rl.oracle import HORIZONS, main
from rl.oracle_runs import ReplayError, query_run
from rl.population import run_population
from rl.runner import RunPaths, run
from rl.variants import make_filter


@pytest.fixture(scope="module")
def rl_run(tmp_path_factory):
    """Three episodes of RL (no filter) whose third collides after 107 steps."""
    where = tmp_path_factory.mktemp("rl")
    cfg = tiny("RL", seed=0, steps=300)
    paths = RunPaths.of(cfg, where, where / "ck")
    records = run(cfg, StopRule(min_episodes=3), paths)
    assert [r["outcome"] for r in records] == ["failure", "failure", "collision"]
    return paths.records, records


def test_collisions_of_a_run_are_queried_from_each_horizon(rl_run):
    path, records = rl_run
    threads = torch.get_num_threads()
    report = query_run(path, filt=make_filter("ssa"), lookahead=20, samples=2)
    # it replays as the sweep's workers run (subnormals flushed, one thread), then gives
    # the process its own mode back
    assert np.float64(5e-324) * np.float64(1.0) != 0.0 and torch.get_num_threads() == threads
    assert report.episodes == 3 and report.collisions == 1
    assert records[2]["steps"] > max(HORIZONS)
    assert all(report.queried[h] == 1 for h in HORIZONS)
    assert all(0 <= report.avoidable[h] <= 1 for h in HORIZONS)
    assert report.infeasible_episodes == 0  # an unfiltered run reports no feasibility
    assert 0.0 <= report.strips_share <= 1.0
    first = query_run(path, episodes=2, filt=make_filter("ssa"), lookahead=20, samples=2)
    assert first.episodes == 2 and first.collisions == 0


def test_a_run_without_a_filter_needs_one_named(rl_run):
    with pytest.raises(ReplayError, match="--filter"):
        query_run(rl_run[0])


def test_a_record_the_replay_does_not_match_is_refused(rl_run, tmp_path):
    path, _ = rl_run
    lines = path.read_text().splitlines()
    rec = json.loads(lines[2])  # episode 1 (after the header)
    rec["min_distance"] += 1e-12
    lines[2] = json.dumps(rec)
    forged = tmp_path / "seed0.jsonl"
    forged.write_text("\n".join(lines) + "\n")
    with pytest.raises(ReplayError, match="episode 1 replays differently"):
        query_run(forged, filt=make_filter("ssa"), lookahead=5, samples=0)


def test_a_record_older_than_a_field_still_replays(rl_run, tmp_path):
    """Records written before the runner counted conflicts lack the field: the same episode."""
    path, _ = rl_run
    lines = path.read_text().splitlines()
    older = [lines[0]] + [
        json.dumps({k: v for k, v in json.loads(x).items() if k != "conflicts"}) for x in lines[1:]
    ]
    assert all("conflicts" not in x for x in older[1:])
    (tmp_path / "seed0.jsonl").write_text("\n".join(older) + "\n")
    report = query_run(tmp_path / "seed0.jsonl", episodes=2, filt=make_filter("ssa"), samples=0)
    assert report.episodes == 2


def test_a_population_run_replays_as_a_population_of_one(tmp_path):
    cfg = dataclasses.replace(
        tiny("SSA+RL", seed=0, steps=400), trainer="population", dtype="portable"
    )
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    done, failed = run_population([cfg], StopRule(min_episodes=2), [paths])
    assert not failed and len(done[0]) == 2
    report = query_run(paths.records, lookahead=5, samples=0)  # the run's own SSA
    assert report.episodes == 2


def test_the_command_line_names_a_missing_file(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--records", str(tmp_path / "none.jsonl")])
    assert exc.value.code == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--episodes", "3"])  # --episodes needs --records
