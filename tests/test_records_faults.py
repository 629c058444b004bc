"""Fault injection: whatever happens to a run's files and processes, a records file holds
episodes 0..n-1 exactly once, or the runner refuses, naming the file and what to do."""

import errno
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rl_helpers import tiny

import rl.records
from rl.config import StopRule
from rl.records import RecordsError, RunLockedError, read_records, run_lock, save_checkpoint
from rl.runner import RunPaths, run

HERE = Path(__file__).parent


def strip(records):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An undisturbed run of 4 episodes, and its checkpoint after 2."""
    base = tmp_path_factory.mktemp("ref")
    cfg = tiny("SSA+RL", seed=1)
    paths = RunPaths.of(cfg, base, base / "ck")
    run(cfg, StopRule(min_episodes=2), paths)
    at_two = base / "at_two.pt"
    shutil.copy(paths.checkpoint, at_two)
    records = run(cfg, StopRule(min_episodes=4), paths)
    return cfg, paths, at_two, strip(records)


def copy_run(reference, tmp_path, checkpoint="end"):
    cfg, paths, at_two, _ = reference
    mine = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    mine.records.parent.mkdir(parents=True)
    mine.checkpoint.parent.mkdir(parents=True)
    shutil.copy(paths.records, mine.records)
    shutil.copy(at_two if checkpoint == "two" else paths.checkpoint, mine.checkpoint)
    # the checkpoint names its records file: rebind the copy to this one (as a run would)
    state = rl.records.load_checkpoint(mine.checkpoint, paths.records, lines_of(paths.records))
    k = state["records_episodes"]
    head = mine.records.read_bytes().split(b"\n")[0] + b"\n"
    save_checkpoint(mine.checkpoint, state, mine.records, lines_of(mine.records)[:k], head)
    return cfg, mine


def lines_of(path):
    return path.read_text().splitlines()[1:]


def test_resume_from_an_older_checkpoint_keeps_every_line(reference, tmp_path):
    cfg, mine = copy_run(reference, tmp_path, checkpoint="two")
    before = mine.records.read_bytes()
    records = run(cfg, StopRule(min_episodes=4), mine)
    assert strip(records) == reference[3]
    assert mine.records.read_bytes() == before  # recomputed, checked, never rewritten


def test_a_recomputed_episode_that_differs_is_refused(reference, tmp_path):
    cfg, mine = copy_run(reference, tmp_path, checkpoint="two")
    lines = mine.records.read_text().splitlines()
    rec = json.loads(lines[4])  # episode 3, after the checkpoint
    rec["reward"] += 1.0
    lines[4] = json.dumps(rec)
    mine.records.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordsError, match="episode 3 recomputed from the checkpoint differs"):
        run(cfg, StopRule(min_episodes=5), mine)
    header = json.loads(lines[0])["header"]  # written on another kind of CPU: said so
    header["machine"] = dict(header["machine"], kind="0" * 16, cpu="Other CPU")
    lines[0] = json.dumps({"header": header})
    mine.records.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordsError, match="computed on another kind of CPU .Other CPU"):
        run(cfg, StopRule(min_episodes=5), mine)


def test_a_second_out_folder_sharing_the_checkpoints_is_refused(reference, tmp_path):
    cfg, paths, _, _ = reference
    other = RunPaths.of(cfg, tmp_path / "other", paths.checkpoint.parents[1])
    assert other.checkpoint == paths.checkpoint and other.records != paths.records
    with pytest.raises(RecordsError, match="belongs to the records"):
        run(cfg, StopRule(min_episodes=6), other)
    assert not other.records.exists() or read_records(other.records)[1] == []


def cut_records(path, cut):
    lines = path.read_text().splitlines()
    if cut == "all":
        path.unlink()
    else:
        path.write_text("\n".join(lines[:3]) + "\n")  # episodes 0, 1 of 4


@pytest.mark.parametrize("cut", ["all", "rollback"])
def test_records_deleted_or_rolled_back_under_a_checkpoint_get_their_lines_back(
    reference, tmp_path, cut, caplog
):
    """The checkpoint carries the lines it is bound to: they are written back."""
    cfg, mine = copy_run(reference, tmp_path)
    whole = mine.records.read_bytes()
    cut_records(mine.records, cut)
    with caplog.at_level("WARNING", logger="rl.runner"):
        assert strip(run(cfg, StopRule(min_episodes=4), mine)) == reference[3]
    assert mine.records.read_bytes() == whole
    assert any("written back from its checkpoint" in m for m in caplog.messages)
    assert strip(run(cfg, StopRule(min_episodes=5), mine))[:4] == reference[3]


@pytest.mark.parametrize("cut", ["all", "rollback"])
def test_an_older_checkpoint_without_its_lines_still_refuses(reference, tmp_path, cut):
    """A checkpoint written before checkpoints carried their lines (the digest only)."""
    import hashlib
    import io

    import torch

    cfg, mine = copy_run(reference, tmp_path)
    state = rl.records.load_checkpoint(mine.checkpoint, mine.records, lines_of(mine.records))
    for key in ("records_lines", "records_head", "records_relative"):
        del state[key]
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    magic = rl.records.MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n"
    mine.checkpoint.write_bytes(magic + payload)
    cut_records(mine.records, cut)
    with pytest.raises(RecordsError, match="deleted, truncated or rolled back") as err:
        run(cfg, StopRule(min_episodes=6), mine)
    assert f"else remove {mine.checkpoint} and run again" in str(err.value)  # what to do
    mine.checkpoint.unlink()  # as it says: the run restarts and checks what is recorded
    assert strip(run(cfg, StopRule(min_episodes=4), mine)) == reference[3]


@pytest.mark.parametrize(
    "damage, match",
    [
        ("corrupt", "not JSON"),
        ("duplicate", "episode 2 belongs there"),
        ("drop", "episode 0 belongs there"),
        ("not_object", "not an object"),
        ("missing_field", "lacks the field"),
        ("no_header", "header"),
    ],
)
def test_damaged_records_are_moved_aside_and_refused(reference, tmp_path, damage, match):
    cfg, mine = copy_run(reference, tmp_path)
    lines = mine.records.read_text().splitlines()
    if damage == "corrupt":
        lines[2] = lines[2][:-1]  # the closing brace gone
    elif damage == "duplicate":
        lines.insert(3, lines[2])
    elif damage == "drop":
        del lines[1]
    elif damage == "not_object":
        lines[2] = "[1, 2]"
    elif damage == "missing_field":
        rec = json.loads(lines[2])
        del rec["reward"]
        lines[2] = json.dumps(rec)
    else:
        del lines[0]
    mine.records.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordsError, match=match) as err:
        run(cfg, StopRule(min_episodes=6), mine)
    assert str(mine.records) in str(err.value) and "moved aside" in str(err.value)
    assert not mine.records.exists() and not mine.checkpoint.exists()
    assert list(mine.records.parent.glob("seed1.jsonl.damaged-*"))
    # running again starts the run afresh: the same records as the undisturbed run
    assert strip(run(cfg, StopRule(min_episodes=4), mine)) == reference[3]


def test_a_torn_last_line_is_cut_off_and_recomputed(reference, tmp_path):
    cfg, mine = copy_run(reference, tmp_path, checkpoint="two")
    raw = mine.records.read_bytes()
    mine.records.write_bytes(raw[: raw.rstrip(b"\n").rfind(b"\n") + 30])  # half of line 4
    assert len(read_records(mine.records)[1]) == 3
    assert strip(run(cfg, StopRule(min_episodes=4), mine)) == reference[3]
    assert [r["episode"] for r in read_records(mine.records)[1]] == [0, 1, 2, 3]


def test_a_torn_last_line_under_a_newer_checkpoint_gets_its_line_back(reference, tmp_path):
    cfg, mine = copy_run(reference, tmp_path)  # checkpoint after episode 3
    raw = mine.records.read_bytes()
    mine.records.write_bytes(raw[: raw.rstrip(b"\n").rfind(b"\n") + 30])
    assert strip(run(cfg, StopRule(min_episodes=4), mine)) == reference[3]
    assert mine.records.read_bytes() == raw


@pytest.mark.parametrize("damage", ["flip", "truncate", "empty", "garbage", "forged"])
def test_damaged_or_forged_checkpoints_are_refused_by_name(reference, tmp_path, damage):
    cfg, mine = copy_run(reference, tmp_path)
    raw = bytearray(mine.checkpoint.read_bytes())
    if damage == "flip":
        raw[len(raw) // 2] ^= 0x01
    elif damage == "truncate":
        raw = raw[: len(raw) // 3]
    elif damage == "empty":
        raw = bytearray()
    elif damage == "garbage":
        raw = bytearray(b"\x00garbage" * 100)
    if damage == "forged":  # a well-formed checkpoint claiming 100 episodes
        import io

        import torch

        payload = raw.partition(b"\n")[2]
        state = torch.load(io.BytesIO(bytes(payload)), weights_only=True)
        state.update(episode=100, records_episodes=100)
        save_checkpoint(mine.checkpoint, state, mine.records, lines_of(mine.records))
    else:
        mine.checkpoint.write_bytes(bytes(raw))
    with pytest.raises(RecordsError) as err:
        run(cfg, StopRule(min_episodes=6), mine)
    assert str(mine.checkpoint) in str(err.value)


def test_a_second_writer_is_refused_at_once_with_the_holders_pid(reference, tmp_path):
    cfg, mine = copy_run(reference, tmp_path)
    with run_lock(mine.records), pytest.raises(RunLockedError, match="this process"):
        run(cfg, StopRule(min_episodes=6), mine)
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; from pathlib import Path; from rl.records import run_lock\n"
         f"with run_lock(Path({str(mine.records)!r})):\n"
         "    print('locked', flush=True); time.sleep(30)"],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(HERE.parent)},
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        start = time.monotonic()
        with pytest.raises(RunLockedError, match=f"process {holder.pid}"):
            run(cfg, StopRule(min_episodes=6), mine)
        assert time.monotonic() - start < 5  # at once, not after a wait
    finally:
        holder.kill()
        holder.wait()
    assert len(run(cfg, StopRule(min_episodes=5), mine)) == 5  # the lock died with it


def test_planted_links_are_never_followed(reference, tmp_path):
    cfg, mine = copy_run(reference, tmp_path, checkpoint="two")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for name in ("seed1.jsonl.tmp", ".seed1.jsonl.tmp"):  # the old fixed names
        (mine.records.parent / name).symlink_to(victim)
    (mine.checkpoint.parent / "seed1.pt.tmp").symlink_to(victim)
    run(cfg, StopRule(min_episodes=5), mine)
    assert victim.read_text() == "precious" and not mine.records.is_symlink()
    link = tmp_path / "linked"
    link.mkdir()
    cfg2, other = copy_run(reference, link)
    target = tmp_path / "elsewhere.jsonl"
    shutil.move(other.records, target)
    other.records.symlink_to(target)
    with pytest.raises(RecordsError, match="symbolic link"):
        run(cfg2, StopRule(min_episodes=6), other)


def test_a_full_disk_while_checkpointing_is_a_clear_error_and_leaves_no_temp(
    reference, tmp_path, monkeypatch
):
    cfg, mine = copy_run(reference, tmp_path)

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rl.records.os, "fsync", full)
    with pytest.raises(RecordsError, match="the disk is full"):
        run(cfg, StopRule(min_episodes=5), mine)
    assert not [p for p in mine.checkpoint.parent.iterdir() if p.name.endswith(".tmp")]
    monkeypatch.undo()
    assert strip(run(cfg, StopRule(min_episodes=5), mine))[:4] == reference[3]


SCRIPT = """
import sys
sys.path.insert(0, {here!r})
from pathlib import Path
from rl_helpers import tiny
from rl.config import StopRule
from rl.runner import RunPaths, run
cfg = tiny("SSA+RL", seed=1)
run(cfg, StopRule(min_episodes=6), RunPaths.of(cfg, Path({res!r}), Path({ck!r})),
    checkpoint_seconds=0.0)
"""


@pytest.mark.slow
def test_kills_at_random_moments_never_break_the_invariant(reference, tmp_path):
    """SIGKILL at random moments (mid-episode, mid-line, mid-checkpoint), then resume:
    the records are always episodes 0..n-1 once each, and the finished run's are the
    undisturbed run's."""
    import random
    import signal

    cfg, _, _, want = reference
    res, ck = tmp_path / "r", tmp_path / "ck"
    paths = RunPaths.of(cfg, res, ck)
    rng = random.Random(11)
    code = SCRIPT.format(here=str(HERE), res=str(res), ck=str(ck))
    for _ in range(4):
        proc = subprocess.Popen(
            [sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(HERE.parent)}
        )
        time.sleep(rng.uniform(1.0, 4.0))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        _, records = read_records(paths.records)
        assert [r["episode"] for r in records] == list(range(len(records)))
    done = run(cfg, StopRule(min_episodes=6), paths)
    assert strip(done)[:4] == want and len(done) == 6
    assert [r["episode"] for r in read_records(paths.records)[1]] == list(range(6))
