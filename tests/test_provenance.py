"""Provenance: headers name the code, runs refuse other code, snapshots pin a commit,
and a recorded run re-runs bit for bit."""

import json
import shutil
from dataclasses import replace

import pytest
from rl_helpers import tiny

from rl.book import machine, machine_note, source_digest
from rl.config import StopRule
from rl.experiments import main
from rl.provenance import REPO, ProvenanceError, reproduce, snapshot
from rl.records import RecordsError
from rl.runner import RunPaths, read_records, run

needs_git = pytest.mark.skipif(
    shutil.which("git") is None or not (REPO / ".git").exists(), reason="needs a git checkout"
)


def _recorded(tmp_path, trainer="single", n=3):
    cfg = replace(tiny("SSA+RL", seed=2, steps=40), trainer=trainer)
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    run(cfg, StopRule(min_episodes=n), paths) if trainer == "single" else _pop(cfg, paths, n)
    return cfg, paths


def _pop(cfg, paths, n):
    from rl.population import run_population

    run_population([cfg], StopRule(min_episodes=n), [paths])  # in-process: no flush mode


@pytest.mark.parametrize("trainer", ["single", "population"])
@pytest.mark.slow
def test_a_recorded_run_reproduces_and_a_changed_number_is_found(tmp_path, trainer, capsys):
    _, paths = _recorded(tmp_path, trainer)
    header, _ = read_records(paths.records)
    assert header["source_digest"] == source_digest() and header["trainer"] == trainer
    assert reproduce(paths.records, 3).exact
    lines = paths.records.read_text().splitlines()
    rec = json.loads(lines[2])
    rec["min_distance"] += 1e-12  # one number, one ulp-ish change: must be found
    lines[2] = json.dumps(rec)
    paths.records.write_text("\n".join(lines) + "\n")
    outcome = reproduce(paths.records, 3)
    assert not outcome.exact and outcome.mismatches[0][0] == 1
    assert "episode 1 (min_distance: recorded" in outcome.report()
    with pytest.raises(SystemExit) as stop:
        main(["reproduce", str(paths.records), "--episodes", "2"])
    assert stop.value.code == 1 and "1 of 2 episodes differ" in capsys.readouterr().out


def test_reproduce_refuses_what_it_cannot_do(tmp_path):
    _, paths = _recorded(tmp_path, n=2)
    with pytest.raises(ProvenanceError, match="ask for 1 to 2"):
        reproduce(paths.records, 5)


def test_a_run_is_not_resumed_by_other_sources(tmp_path):
    cfg, paths = _recorded(tmp_path, n=2)
    lines = paths.records.read_text().splitlines()
    head = json.loads(lines[0])
    head["header"]["source_digest"] = "0" * 16  # as if started by other code
    lines[0] = json.dumps(head)
    paths.records.write_text("\n".join(lines) + "\n")
    paths.checkpoint.unlink()
    with pytest.raises(RecordsError, match="started by sources with digest 0000000000000000"):
        run(cfg, StopRule(min_episodes=3), paths)


@needs_git
def test_snapshot_pins_a_clean_worktree_of_a_commit(tmp_path):
    where = snapshot("HEAD", root=tmp_path)
    import subprocess

    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    assert (where / "rl" / "book.py").exists() and where.name == head.stdout.strip()
    assert snapshot("HEAD", root=tmp_path) == where  # found again, still clean
    (where / "rl" / "book.py").write_text("# edited\n")
    with pytest.raises(ProvenanceError, match="not a clean snapshot"):
        snapshot("HEAD", root=tmp_path)
    subprocess.run(["git", "worktree", "remove", "--force", str(where)], cwd=REPO, check=True)
    with pytest.raises(ProvenanceError, match="rev-parse"):
        snapshot("no-such-commit", root=tmp_path)


def test_allow_mixed_resumes_marks_the_run_and_the_tables_leave_it_out(tmp_path):
    from rl.book import mixed_marker
    from rl.tables import load_runs

    cfg, paths = _recorded(tmp_path, n=2)
    lines = paths.records.read_text().splitlines()
    head = json.loads(lines[0])
    head["header"]["source_digest"] = "0" * 16
    lines[0] = json.dumps(head)
    paths.records.write_text("\n".join(lines) + "\n")
    paths.checkpoint.unlink()  # (its records digest changed with the header)
    records = run(cfg, StopRule(min_episodes=3), paths, allow_mixed=True)
    assert len(records) == 3
    note = json.loads(mixed_marker(paths.records).read_text())
    assert note["episode"] == 0 and note["source_digest"] == source_digest()
    assert load_runs(tmp_path) == {}
    assert [s for s, _ in load_runs(tmp_path, include_mixed=True)["SSA+RL"]] == [2]


def test_every_resume_is_logged_with_its_commit_and_digest(tmp_path):
    from rl.book import resume_log

    cfg, paths = _recorded(tmp_path, n=2)
    assert not resume_log(paths.records).exists()  # a run that never resumed
    run(cfg, StopRule(min_episodes=3), paths)
    run(cfg, StopRule(min_episodes=4), paths)
    notes = [json.loads(x) for x in resume_log(paths.records).read_text().splitlines()]
    assert [n["episode"] for n in notes] == [2, 3]
    assert all(n["source_digest"] == source_digest() and n["commit"] for n in notes)
    assert all(n["machine"] == machine() for n in notes)


@pytest.mark.slow
def test_the_header_names_the_machine_and_a_mismatch_elsewhere_says_so(tmp_path):
    import torch

    _, paths = _recorded(tmp_path, n=2)
    header, _ = read_records(paths.records)
    here = machine()
    assert header["machine"] == here and here["torch"] == torch.__version__
    assert here["isa"] == torch.backends.cpu.get_cpu_capability() and len(here["kind"]) == 16
    assert machine_note(header) == "" and machine_note({}) == ""  # older headers: silent
    lines = paths.records.read_text().splitlines()
    elsewhere = dict(header, machine=dict(here, kind="0" * 16, cpu="Other CPU", isa="AMX"))
    rec = json.loads(lines[2])
    rec["reward"] += 1.0
    paths.records.write_text("\n".join([json.dumps({"header": elsewhere}), lines[1],
                                        json.dumps(rec)]) + "\n")  # fmt: skip
    report = reproduce(paths.records, 2).report()
    assert "1 of 2 episodes differ" in report and "another kind of CPU (Other CPU, AMX" in report


def test_pinned_code_without_bmm16_is_said_to_crawl_on_a_cpu_without_onednn_bf16(
    tmp_path, monkeypatch, capsys
):
    import rl.fused
    from rl.experiments import _warn_slow_bfloat16

    old, new = tmp_path / "old", tmp_path / "new"
    for code, body in ((old, "z2 = torch.bmm(h1, w2_16)\n"), (new, "def bmm16(a, b): ...\n")):
        (code / "rl").mkdir(parents=True)
        (code / "rl" / "fused.py").write_text(body)
    for native in (True, False):
        monkeypatch.setattr(rl.fused, "native_bf16", lambda native=native: native)
        _warn_slow_bfloat16(new)
        _warn_slow_bfloat16(old)
        said = capsys.readouterr().err
        assert ("about 40x slower than float32's" in said) is not native
        assert said.count("warning") == (0 if native else 1)  # the old pin only


def test_bfloat16_populations_are_said_to_be_slower_on_a_cpu_without_onednn_bf16(
    monkeypatch, capsys
):
    import rl.fused
    from rl.experiments import _warn_bfloat16_here

    for native in (True, False):
        monkeypatch.setattr(rl.fused, "native_bf16", lambda native=native: native)
        _warn_bfloat16_here()
        said = capsys.readouterr().err
        assert ("--dtype float32 is faster" in said) is not native
