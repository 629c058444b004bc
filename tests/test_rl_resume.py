"""A run killed with SIGKILL and restarted records every episode once, with the records
an uninterrupted run of the same seed writes."""

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from rl_helpers import tiny

from rl.config import StopRule
from rl.records import digest, load_checkpoint
from rl.runner import RunPaths, read_records, run

HERE = Path(__file__).parent
SCRIPT = """
import sys
sys.path.insert(0, {here!r})
from pathlib import Path
from rl_helpers import tiny
from rl.config import StopRule
from rl.runner import RunPaths, run
cfg = tiny({variant!r}, seed=3)
run(cfg, StopRule(min_episodes={n}), RunPaths.of(cfg, Path({res!r}), Path({ck!r})),
    checkpoint_seconds={every})
"""


def strip(records):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]


def _kill_and_resume(tmp_path, variant, n=8, kill_after=3, every=0.0):
    cfg = tiny(variant, seed=3)
    ref = run(cfg, StopRule(min_episodes=n), RunPaths.of(cfg, tmp_path / "a", tmp_path / "ack"))
    res, ck = tmp_path / "b", tmp_path / "bck"
    paths = RunPaths.of(cfg, res, ck)
    code = SCRIPT.format(
        here=str(HERE), variant=variant, n=n, res=str(res), ck=str(ck), every=every
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(HERE.parent)}
    )
    deadline = time.monotonic() + 120
    while len(read_records(paths.records)[1]) < kill_after:
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = len(read_records(paths.records)[1])
    assert killed_at < n
    resumed = run(cfg, StopRule(min_episodes=n), paths)
    header, on_disk = read_records(paths.records)
    assert [r["episode"] for r in on_disk] == list(range(n))  # each episode exactly once
    assert strip(on_disk) == strip(resumed) == strip(ref)
    assert header["config_hash"] == cfg.config_hash() and header["commit"]
    return killed_at


@pytest.mark.slow
def test_sigkill_then_resume_gives_the_uninterrupted_records(tmp_path):
    _kill_and_resume(tmp_path, "LfD+SSA+RL")


@pytest.mark.slow
def test_resume_with_sparse_checkpoints_recomputes_the_lost_episodes(tmp_path):
    # a checkpoint only at the start: everything after it is dropped and recomputed
    _kill_and_resume(tmp_path, "RND+SSA+RL", n=6, kill_after=4, every=3600.0)


def test_checkpoint_loads_with_weights_only(tmp_path):
    cfg = tiny("PSN+SSA+RL")
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    run(cfg, StopRule(min_episodes=2), paths)
    lines = paths.records.read_text().splitlines()[1:]
    state = load_checkpoint(paths.checkpoint, paths.records, lines)  # weights_only inside
    assert state["records_episodes"] == 2 and state["records_digest"] == digest(lines)
    payload = paths.checkpoint.read_bytes().partition(b"\n")[2]
    assert torch.load(io.BytesIO(payload), weights_only=True)["episode"] == 2
    assert state["episode"] == 2 and state["buffer"]["size"] == sum(
        json.loads(line)["steps"] for line in paths.records.read_text().splitlines()[1:]
    )


def test_finished_run_is_skipped_and_longer_rule_continues_it(tmp_path):
    cfg = tiny("SSA+RL")
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    first = run(cfg, StopRule(min_episodes=3), paths)
    mtime = paths.records.stat().st_mtime_ns
    assert run(cfg, StopRule(min_episodes=3), paths) == first
    assert paths.records.stat().st_mtime_ns == mtime  # not rewritten
    longer = run(cfg, StopRule(min_episodes=5), paths)
    ref = run(cfg, StopRule(min_episodes=5), RunPaths.of(cfg, tmp_path / "r", tmp_path / "rck"))
    assert strip(longer) == strip(ref)
