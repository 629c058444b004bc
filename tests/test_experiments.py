"""The experiments command line: sweeps skip and resume, tables rebuild from records."""

import argparse
import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
from rl_helpers import tiny

from rl.config import StopRule
from rl.experiments import build_parser, main, parse_seeds, sweep
from rl.runner import RunPaths, read_records
from rl.tables import load_runs, table1, table2, write_tables

DATA = Path(__file__).parent / "data" / "results"


def test_table_rebuilds_exactly_from_committed_records(tmp_path):
    shutil.copytree(DATA, tmp_path / "results")
    text = write_tables(tmp_path / "results", cap=60, safety_episodes=50)
    for name in ("table1.md", "table2.md", "table1.csv", "table2.csv"):
        assert (tmp_path / "results" / name).read_text() == (DATA / "expected" / name).read_text()
    assert "Table I" in text and "| SSA+RL | 3/3 |" in text


def test_table_counts_by_hand():
    runs = load_runs(DATA)
    md1, _ = table1(runs, 50)
    # RL fixture: seed s has 10 * (s + 1) collisions and 5 successes in its first 50 episodes
    row = next(line for line in md1.splitlines() if line.startswith("| RL |"))
    assert "| 3/3 | 10.0 [10.0, 10.0] |" in row and "| 40.0 [" in row
    md2, _ = table2(runs, 60)
    ssa = next(line for line in md2.splitlines() if line.startswith("| SSA+RL |"))
    assert "| 3/3 | 2/3 |" in ssa  # seed 2 never reaches 1900 and ran to the cap
    md2, _ = table2(runs, 60, seeds={0, 2})  # only the seeds that ran the protocol
    ssa = next(line for line in md2.splitlines() if line.startswith("| SSA+RL |"))
    assert "| 2/2 | 1/2 |" in ssa


def test_table_two_leaves_out_unfinished_runs_only_among_the_given_seeds(tmp_path):
    """A run shorter than the cap that has not reached the threshold is unfinished; with
    --efficiency-seeds the runs of other seeds do not enter Table II at all."""
    shutil.copytree(DATA, tmp_path / "results")
    main(["table", "--out", str(tmp_path / "results"), "--cap", "60",
          "--efficiency-seeds", "0-1"])  # fmt: skip
    ssa = next(
        line
        for line in (tmp_path / "results" / "table2.md").read_text().splitlines()
        if line.startswith("| SSA+RL |")
    )
    assert "| 2/2 | 2/2 |" in ssa


def test_table_two_from_a_sweep_of_its_own(tmp_path):
    """--efficiency-out: Table II counts the runs of another directory (an efficiency sweep
    of fresh runs), Table I those of OUT; here Table II's directory holds SSA+RL's seeds 0
    and 2 only."""
    shutil.copytree(DATA, tmp_path / "results")
    eff = tmp_path / "eff" / "records" / "ssa-rl"
    eff.mkdir(parents=True)
    for seed in (0, 2):
        shutil.copy(DATA / "records" / "ssa-rl" / f"seed{seed}.jsonl", eff)
    main(["table", "--out", str(tmp_path / "results"), "--cap", "60",
          "--efficiency-out", str(tmp_path / "eff")])  # fmt: skip
    out = tmp_path / "results"
    assert (out / "table1.md").read_text() == (DATA / "expected" / "table1.md").read_text()
    table2_rows = [ln for ln in (out / "table2.md").read_text().splitlines() if ln.startswith("| ")]
    ssa = next(line for line in table2_rows if line.startswith("| SSA+RL |"))
    assert "| 2/2 | 1/2 |" in ssa  # seed 2 never reaches 1900 and ran to the cap
    assert len(table2_rows) == 3  # the header, its rule and SSA+RL: no RL runs there


def _copy_run(src: Path, dst: Path, **changes: object) -> None:
    """Copy a records file with its header's config changed (``td3`` entries merged)."""
    header, *lines = src.read_text().splitlines()
    cfg = json.loads(header)["header"]["config"]
    cfg["td3"] = {**cfg["td3"], **changes.pop("td3", {})}  # type: ignore[dict-item]
    cfg.update(changes)
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text("\n".join([json.dumps({"header": {"config": cfg}}), *lines]) + "\n")


def test_table_three_holds_the_baselines_and_ssa_under_their_conditions(tmp_path):
    """Table III compares the filters: SSA+RL's ablations stay in Table I, and its
    continuous row joins Table III only once a baseline ran continuous too."""
    out = tmp_path / "results"
    shutil.copytree(DATA, out)
    src = DATA / "records" / "ssa-rl" / "seed0.jsonl"
    _copy_run(src, out / "records" / "cbf-rl" / "seed0.jsonl", variant="CBF+RL")
    _copy_run(src, out / "records" / "ssa-abs" / "seed0.jsonl", td3={"absolute_target_noise": True})
    _copy_run(src, out / "records" / "ssa-cont" / "seed0.jsonl", robot_model="continuous")

    def rows(name: str) -> list[str]:
        lines = (out / name).read_text().splitlines()[2:]
        return [line.split(" | ")[0].removeprefix("| ") for line in lines]

    write_tables(out, cap=60)
    assert rows("table3.md") == ["SSA+RL", "CBF+RL"]
    assert rows("table1.md") == ["RL", "SSA+RL", "SSA+RL (abs-noise)", "SSA+RL (continuous)"]
    cbf_cont = out / "records" / "cbf-rl-cont" / "seed0.jsonl"
    _copy_run(src, cbf_cont, variant="CBF+RL", robot_model="continuous")
    write_tables(out, cap=60)
    assert rows("table3.md") == ["SSA+RL", "CBF+RL", "CBF+RL (continuous)", "SSA+RL (continuous)"]


@pytest.mark.parametrize("trainer", ["single", "population"])
@pytest.mark.slow
def test_sweep_skips_finished_runs_and_resumes(tmp_path, trainer):
    cfgs = [replace(tiny("SSA+RL", seed=s, steps=40), trainer=trainer) for s in (0, 1, 2)]
    stop = StopRule(min_episodes=2)
    sweep(cfgs, stop, tmp_path, tmp_path / "ck", workers=2, checkpoint_seconds=0, progress=False)
    paths = [RunPaths.of(c, tmp_path, tmp_path / "ck") for c in cfgs]
    mtimes = [p.records.stat().st_mtime_ns for p in paths]
    sweep(cfgs, stop, tmp_path, tmp_path / "ck", workers=2, progress=False)
    assert [p.records.stat().st_mtime_ns for p in paths] == mtimes  # finished: skipped
    longer = StopRule(min_episodes=3)
    assert (
        sweep(cfgs, longer, tmp_path, tmp_path / "ck", workers=2, progress=False, members=1) == []
    )
    for p in paths:
        header, records = read_records(p.records)
        assert [r["episode"] for r in records] == [0, 1, 2] and header["trainer"] == trainer


@pytest.mark.slow
def test_sweep_through_a_local_ray_instance(tmp_path):
    ray = pytest.importorskip("ray")
    cfgs = [tiny("RL", seed=s, steps=30) for s in (0, 1)]
    cfgs += [replace(tiny("SSA+RL", seed=s, steps=30), trainer="population") for s in (0, 1)]
    try:
        sweep(
            cfgs,
            StopRule(min_episodes=2),
            tmp_path,
            tmp_path / "ck",
            workers=2,
            ray_address="local",
            progress=False,
        )
    finally:
        ray.shutdown()
    for c in cfgs:
        header, records = read_records(RunPaths.of(c, tmp_path, tmp_path / "ck").records)
        assert header["config_hash"] == c.config_hash() and len(records) == 2


def test_cli_help_explains_every_option(capsys):
    parser = build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(subparsers.choices) == {
        "safety", "efficiency", "compare", "table", "plot", "reproduce", "status",
    }  # fmt: skip
    for name, sub in subparsers.choices.items():
        for action in sub._actions:
            assert action.help and action.help.strip(), f"{name} {action.option_strings}: no help"
        with pytest.raises(SystemExit):
            main([name, "--help"])
        assert "``" not in capsys.readouterr().out  # plain text, no RST
    with pytest.raises(SystemExit):
        main(["safety", "--help"])
    out = capsys.readouterr().out
    for option in (
        "--seeds", "--workers", "--ray", "--quick", "--checkpoints", "--robot-model",
        "--trainer", "--members", "--dtype", "--pin", "--allow-mixed",
    ):  # fmt: skip
        assert option in out


def test_parse_seeds():
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("1,4") == [1, 4]


def test_unknown_variant_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["safety", "--variants", "XYZ", "--out", str(tmp_path)])
    assert exc.value.code == 2 and "unknown variant 'XYZ'" in capsys.readouterr().err


def test_plot_writes_a_figure():
    out = DATA.parent / "plot-tmp"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(DATA, out)
    try:
        main(["plot", "--out", str(out)])
        assert (out / "fig4_training_curves.png").stat().st_size > 10_000
    finally:
        shutil.rmtree(out)


def _write_fixture() -> None:  # pragma: no cover - how tests/data/results was made
    """Synthetic records with hand-countable outcomes (python -c 'import test_experiments
    as t; t._write_fixture()' from tests/)."""
    import random

    from rl.config import RunConfig

    rng = random.Random(0)
    for name in ("RL", "SSA+RL"):
        for seed in range(3):
            cfg = RunConfig(variant=name, seed=seed)
            path = RunPaths.of(cfg, DATA, Path("/nonexistent")).records
            path.parent.mkdir(parents=True, exist_ok=True)
            rows = [
                {
                    "header": {
                        "config": cfg.to_dict(),
                        "config_hash": cfg.config_hash(),
                        "commit": "fixture",
                    }
                }
            ]
            n = 50 if name == "RL" else 60
            for i in range(n):
                if name == "RL":
                    outcome = (
                        "collision"
                        if i < 10 * (seed + 1)
                        else "success"
                        if i < 10 * (seed + 1) + 5
                        else "failure"
                    )
                else:
                    late = i >= (10 + 10 * seed) and seed < 2
                    outcome = "success" if late or rng.random() < 0.3 else "failure"
                reward = {"success": 2000.0, "collision": -500.0, "failure": 0.0}[outcome]
                rows.append(
                    {
                        "episode": i,
                        "outcome": outcome,
                        "reward": reward,
                        "learner_reward": reward,
                        "steps": 200 + i,
                        "total_steps": 0,
                        "interventions": 3,
                        "projections": 4,
                        "infeasible_steps": 0,
                        "min_distance": 0.05,
                        "wall_time": 1.0,
                    }
                )
            path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")


def test_index_gain_is_a_run_option_that_keeps_the_papers_hashes(tmp_path):
    from rl.config import RunConfig
    from rl.variants import make_filter

    paper, strong = RunConfig(variant="SSA+RL"), RunConfig(variant="SSA+RL", index_k=4.0)
    assert "index_k" not in paper.to_dict()  # the hash every committed record was made with
    assert strong.to_dict()["index_k"] == 4.0 and strong.config_hash() != paper.config_hash()
    assert RunPaths.of(strong, tmp_path, tmp_path).records.parent.name == "ssa-rl-k4"
    x, obs = [0.0, 0.0, 0.01, 0.0], [[0.1, 0.0, 0.0, 0.0]]  # closing at 0.01: d_dot = -0.01
    phi1 = make_filter("ssa", slots=2)(x, obs, [0.0, 0.0]).phi[0]
    phi4 = make_filter("ssa", slots=2, k=4.0)(x, obs, [0.0, 0.0]).phi[0]
    assert phi4 - phi1 == pytest.approx(-3.0 * -0.01)
    args = build_parser().parse_args(["safety", "--index-k", "4", "--variants", "SSA+RL"])
    assert args.index_k == 4.0
    with pytest.raises(SystemExit):
        build_parser().parse_args(["safety", "--index-k", "-1"])


def test_tables_without_efficiency_data_leave_table_two_out(tmp_path):
    """A safety sweep (or --quick) has no Table II to show: it is left out, and the text
    says where the tables went."""
    shutil.copytree(DATA, tmp_path / "results")
    out = tmp_path / "results"
    (out / "table2.md").unlink(missing_ok=True)
    text = write_tables(out, cap=60, safety_episodes=50, efficiency=False)
    assert "Table II" not in text.split("(no Table II")[0] and "(no Table II" in text
    assert not (out / "table2.md").exists() and (out / "table1.md").exists()
    assert f"tables written to {out / 'table1.md'}" in text
    auto = write_tables(out, cap=60, safety_episodes=1000)  # no run past 1000 episodes
    assert "(no Table II" in auto and not (out / "table2.md").exists()


def test_the_default_precision_is_the_cpus_and_a_run_keeps_its_own(tmp_path, monkeypatch):
    """Without --dtype a new population run takes the faster precision for this CPU
    (bfloat16 only where it is native, else the portable float32, or torch's float32 for
    RND, which the portable kernels do not cover), and a recorded run resumes in the one it
    started with."""
    import rl.fused
    from rl.experiments import _configs, build_parser

    def configs(*extra):
        args = build_parser().parse_args(
            ["safety", "--variants", "SSA+RL", "--seeds", "0-1", "--out", str(tmp_path), *extra]
        )
        return _configs(args)

    for native, want in ((True, "bfloat16"), (False, "portable")):
        monkeypatch.setattr(rl.fused, "native_bf16", lambda native=native: native)
        assert {c.dtype for c in configs()} == {want}
        assert {c.dtype for c in configs("--dtype", "bfloat16")} == {"bfloat16"}
        rnd = {c.dtype for c in configs("--variants", "RND+SSA+RL")}
        assert rnd == {"bfloat16" if native else "float32"}
    started = replace(configs("--dtype", "bfloat16")[1], trainer="population")
    paths = RunPaths.of(started, tmp_path, tmp_path / "checkpoints")
    paths.records.parent.mkdir(parents=True)
    header = {"header": {"config": started.to_dict(), "config_hash": started.config_hash()}}
    paths.records.write_text(json.dumps(header) + "\n")
    monkeypatch.setattr(rl.fused, "native_bf16", lambda: False)
    assert [c.dtype for c in configs()] == ["portable", "bfloat16"]  # seed 1 started so
    older = replace(started, seed=0, dtype="float32")  # a float32 run from before portable
    older_paths = RunPaths.of(older, tmp_path, tmp_path / "checkpoints")
    header = {"header": {"config": older.to_dict(), "config_hash": older.config_hash()}}
    older_paths.records.write_text(json.dumps(header) + "\n")
    assert [c.dtype for c in configs()] == ["float32", "bfloat16"]


@pytest.mark.parametrize(
    ("runs", "workers", "sizes"),
    [
        (1, 2, [1]),
        (6, 2, [3, 3]),
        (16, 2, [8, 8]),
        (30, 2, [15, 15]),
        (6, 1, [6]),
        (3, 4, [1, 1, 1]),
    ],
)
def test_population_runs_are_spread_over_the_workers(tmp_path, runs, workers, sizes):
    """A sweep's last few runs (fewer than a population) still use every worker; more runs
    than ``members`` per worker queue inside the worker's population."""
    from rl.experiments import _jobs

    cfgs = [
        replace(tiny("SSA+RL", seed=s), trainer="population", dtype="portable") for s in range(runs)
    ]
    todo = [(c, RunPaths.of(c, tmp_path, tmp_path / "ck")) for c in cfgs]
    jobs = _jobs(todo, StopRule(min_episodes=1), workers, 8, 60.0)
    assert [len(labels) for _, _, labels in jobs] == sizes
    assert sorted(label for _, _, labels in jobs for label in labels) == sorted(
        f"SSA+RL seed {s}" for s in range(runs)
    )


def test_table_one_has_the_look_ahead_rows(tmp_path):
    """Runs of a predictive variant get their Table I row beside the paper's variants."""
    shutil.copytree(DATA, tmp_path / "results")
    records = tmp_path / "results" / "records"
    shutil.copytree(records / "ssa-rl", records / "predictive-ssa-rl")
    for path in (records / "predictive-ssa-rl").glob("*.jsonl"):
        lines = path.read_text().splitlines()
        head = json.loads(lines[0])
        head["header"]["config"]["variant"] = "Predictive SSA+RL"
        path.write_text("\n".join([json.dumps(head), *lines[1:]]) + "\n")
    text = write_tables(tmp_path / "results", cap=60, safety_episodes=50)
    assert "| Predictive SSA+RL | 3/3 |" in text and "| SSA+RL | 3/3 |" in text
