"""A member that cannot write fails alone, with a message that names the file and the
fix; the compiler is part of a run's provenance; and the small ones: temporary files of a
killed write are swept, a read-only records file is refused rather than rewritten, and a
lock file deleted under a running run lets no second writer in."""

import errno
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from rl_helpers import tiny

import rl.book
import rl.records
from rl.config import StopRule
from rl.population import run_population
from rl.records import RecordsError, read_records, save_checkpoint
from rl.runner import RunPaths, run
from safefilter.cache import compiler_command
from safefilter.errors import CompilerNotFoundError

HERE = Path(__file__).parent
EPISODES = 4


def strip(records):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]


def members():
    return [replace(tiny(v, seed=2), trainer="population") for v in ("SSA+RL", "RL")]


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    base = tmp_path_factory.mktemp("undisturbed")
    configs = members()
    done, failed = run_population(
        configs, StopRule(min_episodes=EPISODES), [RunPaths.of(c, base, base) for c in configs]
    )
    assert failed == {}
    return [strip(done[i]) for i in range(2)]


def _paths(tmp_path):
    return [RunPaths.of(c, tmp_path, tmp_path / "ck") for c in members()]


def test_a_member_whose_checkpoint_folder_is_blocked_fails_alone(undisturbed, tmp_path):
    paths = _paths(tmp_path)
    paths[0].checkpoint.parent.parent.mkdir(parents=True)
    paths[0].checkpoint.parent.write_text("a file where the folder should be")
    done, failed = run_population(
        members(), StopRule(min_episodes=EPISODES), paths, checkpoint_seconds=0.0
    )
    assert list(failed) == [0] and str(paths[0].checkpoint) in failed[0]
    assert "a file stands where a folder should" in failed[0]
    assert strip(done[1]) == undisturbed[1]
    assert [r["episode"] for r in read_records(paths[0].records)[1]] == [0]  # kept, once


class _FullFile:
    """A records file that takes ``room`` more lines, then fails as past ``ulimit -f``."""

    def __init__(self, inner, room):
        self.inner, self.room = inner, room

    def write(self, text):
        if self.room == 0:
            self.inner.write(text[:10])  # part of the line gets there, as with a real limit
            self.inner.flush()
            raise OSError(errno.EFBIG, "File too large")
        self.room -= 1
        return self.inner.write(text)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_a_member_past_the_file_size_limit_fails_alone_and_resumes(
    undisturbed, tmp_path, monkeypatch
):
    paths = _paths(tmp_path)
    real = rl.book.open_append

    def open_append(path):
        out = real(path)
        return _FullFile(out, 2) if path == paths[0].records else out

    monkeypatch.setattr(rl.book, "open_append", open_append)
    done, failed = run_population(members(), StopRule(min_episodes=EPISODES), paths)
    assert list(failed) == [0]
    assert str(paths[0].records) in failed[0] and "ulimit -f" in failed[0]
    assert strip(done[1]) == undisturbed[1]
    assert len(read_records(paths[0].records)[1]) == 2
    assert paths[0].records.read_bytes().endswith(b"}\n")  # no part of the third line
    assert not list(paths[0].records.parent.glob("*.reclaimed-*"))
    monkeypatch.setattr(rl.book, "open_append", real)  # room again: it resumes
    done, failed = run_population(members(), StopRule(min_episodes=EPISODES), paths)
    assert failed == {} and strip(done[0]) == undisturbed[0]


def test_a_checkpoint_of_another_layout_fails_its_member_alone(undisturbed, tmp_path):
    paths = _paths(tmp_path)
    configs = members()
    run_population(configs[:1], StopRule(min_episodes=2), paths[:1], checkpoint_seconds=0.0)
    p = paths[0]
    lines = p.records.read_text().splitlines()
    state = rl.records.load_checkpoint(p.checkpoint, p.records, lines[1:])
    del state["buffer"]
    save_checkpoint(p.checkpoint, state, p.records, lines[1:], (lines[0] + "\n").encode())
    done, failed = run_population(configs, StopRule(min_episodes=EPISODES), paths)
    assert list(failed) == [0] and str(p.checkpoint) in failed[0]
    assert "does not fit this run's trainer" in failed[0] and "'buffer'" in failed[0]
    assert strip(done[1]) == undisturbed[1]


def test_the_compiler_is_part_of_a_runs_provenance(tmp_path, monkeypatch):
    cfg = tiny("SSA+RL", seed=3)
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    run(cfg, StopRule(min_episodes=1), paths)
    header, _ = read_records(paths.records)
    assert header["toolchain"]["cc"] == " ".join(compiler_command())
    assert header["machine"]["features"] == " ".join(rl.book.cpu_features())
    monkeypatch.setenv("CC", "cc -ffp-contract=off")
    with pytest.raises(RecordsError, match="C compiler 'cc'") as err:
        run(cfg, StopRule(min_episodes=2), paths)
    assert "cc -ffp-contract=off" in str(err.value) and "--allow-mixed" in str(err.value)
    assert len(run(cfg, StopRule(min_episodes=2), paths, allow_mixed=True)) == 2
    assert rl.book.mixed_marker(paths.records).exists()
    notes = rl.book.resume_log(paths.records).read_text().splitlines()
    assert "cc -ffp-contract=off" in notes[-1]


@pytest.mark.parametrize("cc", ["no-such-compiler", "no-such-compiler -O2"])
def test_a_cc_that_does_not_exist_is_an_error_not_replaced(cc, monkeypatch):
    monkeypatch.setenv("CC", cc)
    with pytest.raises(CompilerNotFoundError, match="no-such-compiler"):
        compiler_command()


def test_temporaries_of_a_killed_write_are_swept(tmp_path):
    cfg = tiny("SSA+RL", seed=3)
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    run(cfg, StopRule(min_episodes=1), paths)
    left = [
        paths.checkpoint.with_name(f".{paths.checkpoint.name}.k1ll3d.tmp"),
        paths.records.with_name(f".{paths.records.name}.k1ll3d.tmp"),
    ]
    for tmp in left:
        tmp.write_bytes(b"x" * 1000)
    other = paths.records.with_name(".another-run.jsonl.k1ll3d.tmp")
    other.write_bytes(b"not this run's")
    run(cfg, StopRule(min_episodes=2), paths)
    assert not any(t.exists() for t in left) and other.exists()


def test_a_read_only_records_file_is_refused_not_rewritten(tmp_path):
    cfg = tiny("SSA+RL", seed=3)
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    run(cfg, StopRule(min_episodes=2), paths)
    raw = paths.records.read_bytes()
    paths.records.write_bytes(raw[:-9])  # a torn last line
    paths.records.chmod(0o444)
    with pytest.raises(RecordsError, match="read-only") as err:
        run(cfg, StopRule(min_episodes=3), paths)
    assert f"chmod u+w {paths.records}" in str(err.value)
    assert paths.records.read_bytes() == raw[:-9] and paths.records.stat().st_mode & 0o777 == 0o444
    paths.records.chmod(0o644)  # as it says: the run resumes, the file keeps its mode
    assert len(run(cfg, StopRule(min_episodes=3), paths)) == 3
    assert paths.records.stat().st_mode & 0o777 == 0o644


SECOND = """
import sys
sys.path.insert(0, {here!r})
from pathlib import Path
from rl_helpers import tiny
from rl.config import StopRule
from rl.runner import RunPaths, run
cfg = tiny("SSA+RL", seed=3)
run(cfg, StopRule(min_episodes=3), RunPaths.of(cfg, Path({res!r}), Path({res!r}) / "ck"))
"""


def test_a_deleted_lock_file_lets_no_second_writer_in(tmp_path):
    cfg = tiny("SSA+RL", seed=3)
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    seen = {}

    def on_episode(rec):
        if rec["episode"] == 0:  # git clean -X while the run writes, then a second sweep
            paths.records.with_name(paths.records.name + ".lock").unlink()
            code = SECOND.format(here=str(HERE), res=str(tmp_path))
            seen["second"] = subprocess.run(
                [sys.executable, "-c", code],
                env={**os.environ, "PYTHONPATH": str(HERE.parent)},
                capture_output=True,
                text=True,
                timeout=300,
            )

    first = run(cfg, StopRule(min_episodes=2), paths, on_episode=on_episode)
    second = seen["second"]
    assert second.returncode != 0
    assert "is being written by another process, although its lock file" in second.stderr
    assert "remove" not in second.stderr.split("RunLockedError")[-1]  # no advice to delete
    assert [r["episode"] for r in read_records(paths.records)[1]] == [0, 1]
    assert len(first) == 2
