"""Whatever stops a run, its episodes are on disk and it resumes: the records invariant
(``rl.records``) for every way a run can stop, with its records file put back to an
older copy of itself just before (what ``git checkout`` of an older commit does).

The stop comes right after an episode's line is written and before the checkpoint that
follows it, in a process of its own: Ctrl-C (SIGINT), SIGTERM (both close the run's
files, which puts the lines back) and SIGKILL (nothing runs: the checkpoint carries the
lines it is bound to and the resume writes them back). Then the run resumes and must end
with the records of a run that was never disturbed, single trainer and population alike.
"""

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from rl_helpers import tiny

from rl.config import StopRule
from rl.population import run_population
from rl.records import read_records
from rl.runner import RunPaths, run

HERE = Path(__file__).parent
EPISODES, AT = 5, 3  # the put-back and the stop come right after episode AT's line

SCRIPT = """
import os, signal, sys
from dataclasses import replace
from pathlib import Path
sys.path.insert(0, {here!r})
from rl_helpers import tiny
from rl.config import StopRule
from rl.population import run_population
from rl.runner import RunPaths, run

how, trainer, res = {how!r}, {trainer!r}, Path({res!r})
signal.signal(signal.SIGINT, signal.default_int_handler)  # as a shell gives it (a test
# runner's worker may ignore SIGINT, and its children inherit that)

def stop(records):
    lines = records.read_bytes().splitlines(keepends=True)
    tmp = records.with_name(records.name + ".older")
    tmp.write_bytes(b"".join(lines[:3]))  # head -3: the header and episodes 0 and 1
    os.replace(tmp, records)
    os.kill(os.getpid(), getattr(signal, how))

if trainer == "single":
    cfg = tiny("SSA+RL", seed=1)
    paths = RunPaths.of(cfg, res, res / "checkpoints")
    run(cfg, StopRule(min_episodes={episodes}), paths, checkpoint_seconds=0.0,
        on_episode=lambda rec: rec["episode"] == {at} and stop(paths.records))
else:
    members = [replace(tiny(v, seed=2), trainer="population") for v in ("SSA+RL", "RL")]
    paths = [RunPaths.of(c, res, res / "checkpoints") for c in members]
    run_population(members, StopRule(min_episodes={episodes}), paths, checkpoint_seconds=0.0,
                   on_episode=lambda i, rec: i == 0 and rec["episode"] == {at}
                   and stop(paths[0].records))
"""


def strip(records):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]


def _single():
    return tiny("SSA+RL", seed=1)


def _members():
    return [replace(tiny(v, seed=2), trainer="population") for v in ("SSA+RL", "RL")]


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    base = tmp_path_factory.mktemp("undisturbed")
    cfg = _single()
    single = strip(run(cfg, StopRule(min_episodes=EPISODES), RunPaths.of(cfg, base, base)))
    members = _members()
    done, failed = run_population(
        members, StopRule(min_episodes=EPISODES), [RunPaths.of(c, base, base) for c in members]
    )
    assert failed == {}
    return {"single": [single], "population": [strip(done[i]) for i in range(2)]}


@pytest.mark.parametrize("trainer", ["single", "population"])
@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM", "SIGKILL"])
@pytest.mark.slow
def test_records_put_back_then_stopped_lose_nothing(undisturbed, tmp_path, how, trainer):
    res = tmp_path / "out"
    code = SCRIPT.format(
        here=str(HERE), how=how, trainer=trainer, res=str(res), episodes=EPISODES, at=AT
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "PYTHONPATH": str(HERE.parent)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode != 0, proc.stderr  # stopped, not finished
    configs = [_single()] if trainer == "single" else _members()
    paths = [RunPaths.of(c, res, res / "checkpoints") for c in configs]
    disturbed = paths[0].records
    _, kept = read_records(disturbed)
    if how == "SIGKILL":  # nothing ran: the file is the older copy, the checkpoint is ahead
        assert len(kept) == 2
    else:  # the run closed its files on the way out: every line it wrote is back
        assert [r["episode"] for r in kept] == list(range(AT + 1))
    if trainer == "single":
        got = [strip(run(configs[0], StopRule(min_episodes=EPISODES), paths[0]))]
    else:
        done, failed = run_population(configs, StopRule(min_episodes=EPISODES), paths)
        assert failed == {}
        got = [strip(done[i]) for i in range(2)]
    assert got == undisturbed[trainer]
    for p, want in zip(paths, undisturbed[trainer], strict=True):
        assert strip(read_records(p.records)[1]) == want  # once each, in order


def test_a_moved_results_folder_resumes(undisturbed, tmp_path):
    """Checkpoints are bound to their records by content and by where the records lie
    relative to them, so ``mv OUT OUT2`` (or a worker that mounts OUT elsewhere) resumes."""
    cfg = _single()
    first = tmp_path / "OUT"
    run(cfg, StopRule(min_episodes=2), RunPaths.of(cfg, first, first / "checkpoints"))
    moved = tmp_path / "OUT2"
    first.rename(moved)
    got = run(cfg, StopRule(min_episodes=EPISODES), RunPaths.of(cfg, moved, moved / "checkpoints"))
    assert strip(got) == undisturbed["single"][0]
