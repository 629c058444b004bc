"""The population trainer: members that never depend on each other, checkpoints that are
a single run's, resume after SIGKILL that is exact."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from rl_helpers import TINY_TD3, all_weights, learner_batch, learners, tiny

from rl.config import RunConfig, StopRule, TD3Config
from rl.population import run_population
from rl.records import load_checkpoint, run_lock, save_checkpoint
from rl.runner import RunPaths, read_records, run
from rl.stacked import StackedTD3

HERE = Path(__file__).parent
MIX = ("SSA+RL", "RL", "LfD+SSA+RL", "RND+RL", "PSN+SSA+RL")


def member(variant, seed, dtype="float32"):
    return replace(tiny(variant, seed=seed), trainer="population", dtype=dtype)


def strip(records):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]


def train(tmp, cfgs, n=4, members=8):
    paths = [RunPaths.of(c, tmp, tmp / "ck") for c in cfgs]
    done, failed = run_population(
        cfgs, StopRule(min_episodes=n), paths, members=members, checkpoint_seconds=0
    )
    assert failed == {}
    return {(c.variant, c.seed): strip(done[i]) for i, c in enumerate(cfgs)}


def _agents(n, hidden):
    return learners(n, replace(TD3Config(), hidden=hidden))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16", "portable"])
@pytest.mark.parametrize("hidden", [32, 256])
def test_a_stacked_learner_is_the_same_alone_and_among_others(dtype, hidden):
    alone, gens = _agents(1, hidden)
    crowd, crowd_gens = _agents(4, hidden)
    lone, many = StackedTD3(alone, gens, dtype), StackedTD3(crowd, crowd_gens, dtype)
    for k in range(5):  # members 1 and 3 skip some updates: their own step counts
        lone.update([learner_batch(0, k)])
        many.update(
            [learner_batch(0, k), learner_batch(1, k) if k % 2 else None, learner_batch(2, k), None]
        )
    assert torch.equal(all_weights(alone[0]), all_weights(crowd[0]))
    assert crowd[0].updates == 5 and crowd[1].updates == 2 and crowd[3].updates == 0
    assert not torch.equal(all_weights(crowd[0]), all_weights(crowd[2]))  # they learned apart


def test_stacking_changes_no_weight_and_export_restores_the_optimisers():
    agents, gens = _agents(3, 32)
    for a in agents:  # a few plain steps first, so that the optimisers have state
        a.update(learner_batch(0, 0))
        a.update(learner_batch(0, 1))
    before = [all_weights(a).clone() for a in agents]
    states = [a.critic_opt.state_dict() for a in agents]
    stack = StackedTD3(agents, gens, "float32")
    assert all(torch.equal(b, all_weights(a)) for b, a in zip(before, agents, strict=True))
    for slot, (a, want) in enumerate(zip(agents, states, strict=True)):
        stack.export(slot)
        got = a.critic_opt.state_dict()
        for k, st in want["state"].items():
            for name in ("step", "exp_avg", "exp_avg_sq"):
                assert torch.equal(got["state"][k][name], st[name])


@pytest.mark.slow
def test_a_members_records_do_not_depend_on_its_companions(tmp_path):
    cfgs = [member(v, seed) for seed, v in enumerate(MIX)]
    together = train(tmp_path / "all", cfgs)
    alone = {}
    for c in cfgs:
        alone |= train(tmp_path / f"one-{c.seed}", [c])
    pairs = train(tmp_path / "pairs", cfgs[::-1], members=2)  # another order, other slots
    assert together == alone == pairs
    assert sum(r["steps"] for r in together[("SSA+RL", 0)]) > TINY_TD3.learning_starts


def test_population_header_and_identity(tmp_path):
    cfg = member("SSA+RL", 1, dtype="bfloat16")
    train(tmp_path, [cfg], n=2)
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    header, records = read_records(paths.records)
    assert header["trainer"] == "population" and header["dtype"] == "bfloat16"
    assert len(header["source_digest"]) == 16 and header["commit"]
    assert header["config"]["trainer"] == "population"
    single = replace(cfg, trainer="single", dtype="float32")
    assert single.config_hash() != cfg.config_hash() != replace(cfg, dtype="float32").config_hash()
    assert "trainer" not in single.to_dict()  # the single trainer's hashes are unchanged
    with pytest.raises(ValueError, match="config hash"):  # a single run cannot resume it
        run(single, StopRule(min_episodes=3), paths)


def test_member_checkpoint_is_its_own(tmp_path):
    cfgs = [member("SSA+RL", 0), member("RL", 1), member("LfD+SSA+RL", 2)]
    train(tmp_path, cfgs, n=3)
    paths = RunPaths.of(cfgs[1], tmp_path, tmp_path / "ck")
    _, records = read_records(paths.records)
    lines = paths.records.read_text().splitlines()[1:]
    state = load_checkpoint(paths.checkpoint, paths.records, lines)
    weight = state["agent"]["actor"]["net.0.weight"]
    assert weight.shape == (TINY_TD3.hidden, 6)
    assert weight.untyped_storage().nbytes() == weight.numel() * 4  # not the whole stack
    assert state["episode"] == 3 and state["agent"]["critic_opt"]["state"]


def test_bad_populations_are_refused(tmp_path):
    with pytest.raises(ValueError, match="trainer='population' only"):
        run_population([tiny("RL")], StopRule(), [RunPaths.of(tiny("RL"), tmp_path, tmp_path)])
    mixed = [member("RL", 0), replace(member("RL", 1), dtype="bfloat16")]
    with pytest.raises(ValueError, match="share one TD3 config and dtype"):
        run_population(mixed, StopRule(), [RunPaths.of(c, tmp_path, tmp_path) for c in mixed])
    with pytest.raises(ValueError, match="needs trainer='population'"):
        RunConfig(dtype="bfloat16")
    with pytest.raises(ValueError, match="CPO trains one run per process"):
        RunConfig(variant="CPO", trainer="population")


@pytest.mark.parametrize(
    "why, says",
    [
        ("another config's records", "someone-else"),
        ("another writer", "RunLockedError"),  # a second sweep on the same run
        ("a checkpoint ahead of its records", "deleted, truncated or rolled back"),
    ],
)
def test_a_member_that_cannot_start_fails_alone(tmp_path, why, says):
    cfgs = [member("RL", 0), member("SSA+RL", 1)]
    paths = [RunPaths.of(c, tmp_path, tmp_path / "ck") for c in cfgs]
    bad = paths[0]
    bad.records.parent.mkdir(parents=True)
    held = contextlib.ExitStack()
    if why == "another config's records":
        bad.records.write_text('{"header": {"config_hash": "someone-else"}}\n')
    elif why == "another writer":
        held.enter_context(run_lock(bad.records))
    else:  # the checkpoint of episode 2 over a file that holds none
        want = cfgs[0].config_hash()
        bad.records.write_text(json.dumps({"header": {"config_hash": want}}) + "\n")
        state = {"config_hash": want, "episode": 2}
        save_checkpoint(bad.checkpoint, state, bad.records, ["{}", "{}"])
    with held:
        done, failed = run_population(cfgs, StopRule(min_episodes=2), paths, checkpoint_seconds=0)
    assert list(failed) == [0] and says in failed[0]
    assert [r["episode"] for r in done[1]] == [0, 1]


SCRIPT = """
import sys
sys.path.insert(0, {here!r})
from dataclasses import replace
from pathlib import Path
from rl_helpers import tiny
from rl.config import StopRule
from rl.population import run_population
from rl.runner import RunPaths
cfgs = [replace(tiny(v, seed=s), trainer="population") for s, v in {members!r}]
paths = [RunPaths.of(c, Path({res!r}), Path({ck!r})) for c in cfgs]
run_population(cfgs, StopRule(min_episodes={n}), paths, members=2, checkpoint_seconds=0)
"""


@pytest.mark.slow
def test_sigkill_then_resume_gives_the_uninterrupted_records(tmp_path):
    mix = [(0, "SSA+RL"), (1, "RND+RL"), (2, "PSN+RL")]
    cfgs = [member(v, s) for s, v in mix]
    n = 6
    ref = train(tmp_path / "ref", cfgs, n=n, members=2)
    res, ck = tmp_path / "b", tmp_path / "bck"
    code = SCRIPT.format(here=str(HERE), members=mix, n=n, res=str(res), ck=str(ck))
    proc = subprocess.Popen(
        [sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(HERE.parent)}
    )
    first = RunPaths.of(cfgs[0], res, ck)
    deadline = time.monotonic() + 120
    while len(read_records(first.records)[1]) < 3:
        assert proc.poll() is None, "the population ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(read_records(first.records)[1]) < n
    resumed = train(res, cfgs, n=n, members=3)  # resumed with other companions, too
    assert resumed == ref
    for c in cfgs:
        lines = RunPaths.of(c, res, ck).records.read_text().splitlines()
        assert [json.loads(x)["episode"] for x in lines[1:]] == list(range(n))


def test_a_member_whose_recomputed_episode_differs_fails_alone(tmp_path):
    cfgs = [member("RL", 0), member("SSA+RL", 1)]
    train(tmp_path, cfgs, n=3)
    bad = RunPaths.of(cfgs[0], tmp_path, tmp_path / "ck")
    lines = bad.records.read_text().splitlines()
    rec = json.loads(lines[2])
    rec["reward"] += 1.0  # episode 1 no longer what the code computes
    lines[2] = json.dumps(rec)
    bad.records.write_text("\n".join(lines) + "\n")
    bad.checkpoint.unlink()  # so the run restarts from episode 0 and recomputes
    paths = [RunPaths.of(c, tmp_path, tmp_path / "ck") for c in cfgs]
    done, failed = run_population(cfgs, StopRule(min_episodes=4), paths, checkpoint_seconds=0)
    assert list(failed) == [0] and "episode 1 recomputed" in failed[0]
    assert [r["episode"] for r in done[1]] == [0, 1, 2, 3]


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.slow
def test_a_resumed_member_gives_the_uninterrupted_records(tmp_path, dtype):
    # every variant whose episode starts with a draw (PSN's perturbed actor is drawn when
    # a member joins: on resume, before its weights are views of the stack)
    cfgs = [member(v, s, dtype) for s, v in enumerate(("PSN+SSA+RL", "PSN+RL", "RND+SSA+RL"))]
    ref = train(tmp_path / "ref", cfgs, n=5)
    train(tmp_path / "b", cfgs, n=2)
    assert train(tmp_path / "b", cfgs[::-1], n=5, members=2) == ref
