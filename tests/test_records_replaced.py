"""A records file replaced, cut or deleted while its run writes it (``git stash`` and
``stash pop``, ``git checkout`` of an older commit, an editor's save, ``rm``) loses
nothing: the run puts back what it wrote and goes on writing at the path, or, where the
path now holds something else, leaves that alone, saves its own lines beside it and stops.

Before this, a run kept appending to the file it had opened, which such an event had
unlinked: every later episode went into a deleted file, and the loss showed only at the
next resume ("the records were deleted, truncated or rolled back")."""

import json
import os
from dataclasses import replace

import pytest
from rl_helpers import tiny

from rl.config import StopRule
from rl.population import run_population
from rl.records import RecordsError, read_records
from rl.runner import RunPaths, run

EPISODES = 4
AT = 1  # the disturbance comes right after this episode's record


def strip(records):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]


def _put(path, data):
    """Replace ``path`` by a new file holding ``data``, as git and most editors do."""
    tmp = path.with_name(path.name + ".new")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _lines(path):
    return path.read_bytes().splitlines(keepends=True)


def disturb(path, how):
    lines = _lines(path)
    if how == "identical copy":  # git stash, then git stash pop; cp to a file and back
        _put(path, b"".join(lines))
    elif how == "older commit":  # git checkout of a commit that held the first episode
        _put(path, b"".join(lines[:2]))
    elif how == "header only":
        _put(path, lines[0])
    elif how == "torn copy":  # a copy cut mid-line
        _put(path, b"".join(lines)[:-7])
    elif how == "deleted":
        path.unlink()
    elif how == "truncated in place":  # the same file, cut (an editor that writes in place)
        with open(path, "r+b") as f:
            f.truncate(len(lines[0]))
    elif how == "another run's records":
        head = json.loads(lines[0])
        head["header"]["config_hash"] = "0" * 16
        _put(path, (json.dumps(head) + "\n").encode() + b"".join(lines[1:]))
    elif how == "an edited line":
        rec = json.loads(lines[1])
        rec["reward"] += 1.0
        _put(path, lines[0] + (json.dumps(rec) + "\n").encode() + b"".join(lines[2:]))
    else:
        raise AssertionError(how)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An undisturbed single run and an undisturbed population of two, 4 episodes each."""
    base = tmp_path_factory.mktemp("undisturbed")
    cfg = tiny("SSA+RL", seed=1)
    single = strip(run(cfg, StopRule(min_episodes=EPISODES), RunPaths.of(cfg, base, base)))
    members = [replace(tiny(v, seed=2), trainer="population") for v in ("SSA+RL", "RL")]
    done, failed = run_population(
        members, StopRule(min_episodes=EPISODES), [RunPaths.of(c, base, base) for c in members]
    )
    assert failed == {}
    return cfg, single, members, [strip(done[i]) for i in range(2)]


def _single(reference, tmp_path, how):
    cfg, want, _, _ = reference
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")

    def on_episode(rec):
        if rec["episode"] == AT:
            disturb(paths.records, how)

    got = run(cfg, StopRule(min_episodes=EPISODES), paths, on_episode=on_episode)
    return cfg, paths, want, got


@pytest.mark.parametrize(
    "how",
    ["identical copy", "older commit", "header only", "torn copy", "deleted",
     "truncated in place"],
)  # fmt: skip
def test_an_earlier_state_put_in_its_place_gets_back_every_line(reference, tmp_path, how, caplog):
    with caplog.at_level("WARNING", logger="rl.runner"):
        cfg, paths, want, got = _single(reference, tmp_path, how)
    said = "an identical copy" if how == "identical copy" else "missing and are written back"
    assert [str(paths.records) in m and said in m for m in caplog.messages] == [True]
    assert strip(got) == want
    assert strip(read_records(paths.records)[1]) == want  # every episode is in the file
    longer = run(cfg, StopRule(min_episodes=EPISODES + 2), paths)  # and the run resumes
    assert strip(longer)[:EPISODES] == want and len(longer) == EPISODES + 2
    assert [r["episode"] for r in read_records(paths.records)[1]] == list(range(EPISODES + 2))


@pytest.mark.parametrize("how", ["another run's records", "an edited line"])
def test_another_file_put_in_its_place_is_left_alone_and_the_run_stops(reference, tmp_path, how):
    cfg, want, _, _ = reference
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    seen = {}

    def on_episode(rec):
        if rec["episode"] == AT:
            disturb(paths.records, how)
            seen["theirs"] = paths.records.read_bytes()

    with pytest.raises(RecordsError, match="not an earlier state") as err:
        run(cfg, StopRule(min_episodes=EPISODES), paths, on_episode=on_episode)
    assert paths.records.read_bytes() == seen["theirs"]  # not overwritten
    (side,) = paths.records.parent.glob(paths.records.name + ".reclaimed-*")
    assert str(side) in str(err.value)
    _, ours = read_records(side)
    assert strip(ours) == want[: AT + 1]  # the run's own lines, as it wrote them
    os.replace(side, paths.records)  # put back as the message says: the run resumes
    assert strip(run(cfg, StopRule(min_episodes=EPISODES), paths)) == want


def test_a_population_member_gets_its_lines_back_and_the_others_are_untouched(reference, tmp_path):
    _, _, members, want = reference
    paths = [RunPaths.of(c, tmp_path, tmp_path / "ck") for c in members]

    def on_episode(i, rec):
        if i == 0 and rec["episode"] == AT:
            disturb(paths[0].records, "older commit")

    done, failed = run_population(
        members, StopRule(min_episodes=EPISODES), paths, on_episode=on_episode
    )
    assert failed == {}
    assert [strip(done[i]) for i in range(2)] == want
    assert [strip(read_records(p.records)[1]) for p in paths] == want
