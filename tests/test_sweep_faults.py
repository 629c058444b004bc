"""Sweeps under faults: a failed run fails itself only, no run outlives the sweep, and
every bad command-line value is one line and exit status 2."""

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
from rl_helpers import job_env, job_killed, job_ok, job_raises, tiny

from rl.config import StopRule
from rl.experiments import main, sweep
from rl.processes import run_all, with_huge_pages

HERE = Path(__file__).parent


@pytest.mark.slow
def test_a_failed_or_killed_run_fails_itself_only():
    jobs = [(1,), ("boom",), (None,), (4,)]
    funcs = [job_ok, job_raises, job_killed, job_ok]
    outcomes = [run_all(f, [a], workers=1)[0] for f, a in zip(funcs, jobs, strict=True)]
    assert outcomes[0].error is None and outcomes[0].value == 2
    assert outcomes[1].error == "ValueError: boom"
    assert "killed by signal 9" in outcomes[2].error and "OOM" in outcomes[2].error
    assert outcomes[3].value == 8
    mixed = run_all(job_ok, [(i,) for i in range(5)], workers=2)
    assert [o.value for o in mixed] == [0, 2, 4, 6, 8]


def test_workers_start_with_malloc_on_huge_pages(monkeypatch):
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    (outcome,) = run_all(job_env, [("GLIBC_TUNABLES",)], workers=1)
    assert outcome.value == "glibc.malloc.hugetlb=1"
    assert "GLIBC_TUNABLES" not in os.environ  # the sweep's own process as it was
    mine = {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}
    assert (
        with_huge_pages(mine)["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    )
    assert with_huge_pages({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) == {
        "GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"
    }  # the user's choice stands


@pytest.mark.slow
def test_no_run_outlives_a_killed_sweep(tmp_path):
    pid_file = tmp_path / "child.pid"
    code = (
        f"import sys; sys.path.insert(0, {str(HERE)!r})\n"
        "from rl_helpers import job_sleeps\n"
        "from rl.processes import run_all\n"
        f"run_all(job_sleeps, [({str(pid_file)!r},)], workers=1)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(HERE.parent)}
    )
    deadline = time.monotonic() + 60
    while not pid_file.exists() or not pid_file.read_text():
        assert time.monotonic() < deadline and parent.poll() is None
        time.sleep(0.05)
    child = int(pid_file.read_text())
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return  # the run died with its sweep
        time.sleep(0.1)
    os.kill(child, signal.SIGKILL)
    pytest.fail("the run's process outlived the sweep by 10 s")


@pytest.mark.parametrize("trainer", ["single", "population"])
@pytest.mark.slow
def test_a_sweep_reports_failed_runs_and_keeps_the_others(tmp_path, trainer):
    good, bad = (replace(tiny(v, seed=0), trainer=trainer) for v in ("SSA+RL", "RL"))
    stop = StopRule(min_episodes=1)
    from rl.runner import RunPaths

    bad_paths = RunPaths.of(bad, tmp_path, tmp_path / "ck")
    bad_paths.records.parent.mkdir(parents=True)
    bad_paths.records.write_text('{"header": {"config_hash": "another run"}}\n')
    failures = sweep([good, bad], stop, tmp_path, tmp_path / "ck", workers=2, progress=False)
    assert len(failures) == 1 and failures[0].startswith("RL seed 0: ValueError:")
    assert "config hash" in failures[0] and "\n" not in failures[0]
    good_paths = RunPaths.of(good, tmp_path, tmp_path / "ck")
    assert len(good_paths.records.read_text().splitlines()) == 2  # header + 1 episode


@pytest.mark.parametrize(
    "args",
    [
        ["--workers", "0"],
        ["--workers", "-3"],
        ["--episodes", "0"],
        ["--episodes", "-1"],
        ["--checkpoint-seconds", "nan"],
        ["--checkpoint-seconds", "-1"],
        ["--max-episode-steps", "-1"],
        ["--max-episode-steps", "0"],
        ["--seeds", str(2**64)],
        ["--seeds", "0-100000000"],
        ["--seeds", "3-1"],
        ["--seeds", "1,1"],
        ["--seeds", "x"],
        ["--variants", "XYZ"],
        ["--variants", "RL", "RL"],
        ["--out", "/dev/null/x"],
        ["--cpo-batch-steps", "-5000"],
    ],
)
def test_bad_values_are_one_line_and_exit_2(args, tmp_path, capsys):
    argv = ["safety", "--out", str(tmp_path), "--no-progress", *args]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error:" in err, err
