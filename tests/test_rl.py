"""TD3 and the paper's learning techniques, each checked on constructed data; every
variant runs through the same loop."""

import numpy as np
import pytest
import torch
from rl_helpers import TINY_TD3, tiny

from rl.buffers import ReplayBuffer
from rl.config import StopRule, TD3Config, threshold_episode
from rl.exploration import RND, perturbed_copy
from rl.runner import RunPaths, Trainer, learner_reward, run
from rl.td3 import TD3, Batch
from rl.variants import ALL_VARIANTS, slug, variant


@pytest.mark.slow
def test_td3_learns_a_one_dimensional_reach():
    """x' = clip(x + 0.1 a), reward -|x' - 0.5|, 40 steps from x = -0.5: the optimum is
    about -3.6, a policy that does not move gets -40."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = TD3Config(hidden=64, batch_size=64, learning_starts=200, exploration_noise=0.3)
    agent, buf = TD3(1, 1, cfg), ReplayBuffer(1, 1, 10_000)

    def episode(train: bool) -> float:
        x, total = np.array([-0.5]), 0.0
        for t in range(40):
            a = agent.act(x)
            if train:
                a = np.clip(a + rng.normal(0, cfg.exploration_noise, 1), -1, 1)
            nx = np.clip(x + 0.1 * a, -1, 1)
            r = -abs(float(nx[0]) - 0.5)
            total += r
            if train:
                buf.add(x, a, r, nx, False, t == 39)  # the time limit truncates
                if buf.size > cfg.learning_starts:
                    agent.update(buf.sample(cfg.batch_size, rng, agent.device))
            x = nx
        return total

    for _ in range(75):  # 3000 steps
        episode(train=True)
    assert episode(train=False) > -6.0


def test_terminated_does_not_bootstrap_truncated_does():
    agent = TD3(2, 1, TD3Config(hidden=8))
    obs = torch.zeros(2, 2)
    b = Batch(
        obs, torch.zeros(2, 1), torch.tensor([[1.0], [1.0]]), obs, torch.tensor([[1.0], [0.0]])
    )
    torch.manual_seed(0)
    target = agent.td_target(b)
    torch.manual_seed(0)
    noise = (torch.randn(2, 1) * 0.2).clamp(-0.5, 0.5)
    next_act = (agent.actor_target(obs) + noise).clamp(-1, 1)
    q = torch.min(*agent.critic_target(obs, next_act))
    assert target[0].item() == 1.0  # a collision or the goal: no future
    assert target[1].item() == pytest.approx(1.0 + 0.99 * q[1].item())


def test_runner_stores_time_limit_as_truncated_not_terminated(tmp_path):
    cfg = tiny("RL", steps=30)
    trainer = Trainer(cfg)
    rec = trainer.run_episode()
    last = trainer.buffer.size - 1
    if rec["outcome"] == "failure":  # the time limit ended it
        assert trainer.buffer.truncated[last, 0] == 1 and trainer.buffer.terminated[last, 0] == 0
    else:
        assert trainer.buffer.terminated[last, 0] == 1
    assert trainer.buffer.truncated[:last].sum() == 0


def test_lfd_batches_take_forty_percent_from_demonstrations(monkeypatch):
    trainer = Trainer(tiny("LfD+SSA+RL"))
    for _ in range(200):
        trainer.buffer.add(np.zeros(6), np.zeros(2), 0.0, np.zeros(6), False, False)
        trainer.demo.add(np.ones(6), np.full(2, 8.0), 0.0, np.ones(6), False, False)
    seen = []
    monkeypatch.setattr(trainer.agent, "update", lambda b: seen.append(b))
    trainer.update()
    batch = seen[0]
    assert batch.obs.shape[0] == TINY_TD3.batch_size
    from_demo = int((batch.obs[:, 0] == 1).sum())
    assert from_demo == round(0.4 * TINY_TD3.batch_size)
    assert torch.all(batch.act[batch.obs[:, 0] == 1] == 8.0)  # the filter's action, kept


@pytest.mark.parametrize("buffers", ["disjoint", "both"])
def test_lfd_filtered_transitions_go_to_the_demonstrations_only_by_default(buffers):
    from dataclasses import replace

    trainer = Trainer(replace(tiny("LfD+SSA+RL", steps=200), lfd_buffers=buffers))
    trainer.begin_episode()
    while trainer.demo.size == 0 or trainer.buffer.size == 0:
        if trainer.env_step():
            trainer.end_episode()
            trainer.begin_episode()
    steps = trainer.total_steps + trainer._ep.steps
    assert trainer.demo.size + trainer.buffer.size == steps + (
        trainer.demo.size if buffers == "both" else 0
    )
    for i in range(trainer.demo.size):  # a demonstration holds the filter's action
        row = trainer.demo.obs[i]
        hits = np.flatnonzero((trainer.buffer.obs[: trainer.buffer.size] == row).all(axis=1))
        assert (hits.size > 0) == (buffers == "both")


def test_lfd_buffers_option_keeps_the_old_hashes():
    old = tiny("LfD+SSA+RL").to_dict()
    del old["lfd_buffers"]
    from rl.config import RunConfig

    assert RunConfig.from_dict(old).lfd_buffers == "both"  # a record from before the option
    assert RunConfig.from_dict(old).config_hash() != tiny("LfD+SSA+RL").config_hash()
    assert "lfd_buffers" not in tiny("SSA+RL").to_dict()  # other variants: unchanged
    from pathlib import Path

    from rl.records import read_records

    committed = Path(__file__).parent.parent / "results/records/lfd-ssa-rl/seed0.jsonl"
    header, _ = read_records(committed)
    assert RunConfig.from_dict(header["config"]).config_hash() == header["config_hash"]


def test_lfd_waits_for_more_than_128_demonstrations(monkeypatch):
    trainer = Trainer(tiny("LfD+SSA+RL"))
    for _ in range(128):
        trainer.buffer.add(np.zeros(6), np.zeros(2), 0.0, np.zeros(6), False, False)
        trainer.demo.add(np.ones(6), np.zeros(2), 0.0, np.ones(6), False, False)
    seen = []
    monkeypatch.setattr(trainer.agent, "update", lambda b: seen.append(b))
    trainer.update()
    assert int((seen[0].obs[:, 0] == 1).sum()) == 0


def test_penalty_is_the_squared_correction_on_safety_steps_only():
    a = np.array([0.005, 0.005])
    info = {"safety_intervened": True, "u_applied": np.array([-0.01, 0.0])}
    assert learner_reward(2000.0, a, info, penalty=True) == pytest.approx(
        2000.0 - 0.015**2 - 0.005**2
    )
    assert learner_reward(2000.0, a, info, penalty=False) == 2000.0
    info["safety_intervened"] = False  # a projection onto the speed limit is not penalised
    assert learner_reward(0.0, a, info, penalty=True) == 0.0


def test_psn_perturbs_every_weight_by_the_stated_noise():
    agent = TD3(6, 2, TD3Config())
    before = [p.clone() for p in agent.actor.parameters()]
    noisy = perturbed_copy(agent.actor, 0.1, torch.Generator().manual_seed(1))
    again = perturbed_copy(agent.actor, 0.1, torch.Generator().manual_seed(1))
    diffs = torch.cat([(q - p).flatten() for p, q in zip(before, noisy.parameters(), strict=True)])
    assert diffs.std().item() == pytest.approx(0.1, rel=0.02)
    assert torch.all(diffs != 0) and abs(diffs.mean().item()) < 0.002
    for p, q in zip(agent.actor.parameters(), before, strict=True):
        assert torch.equal(p, q)  # the learner's actor is untouched
    for p, q in zip(noisy.parameters(), again.parameters(), strict=True):
        assert torch.equal(p, q)  # seeded


def test_rnd_intrinsic_reward_falls_on_revisited_states():
    torch.manual_seed(0)
    rnd = RND(6, hidden=128, out=64)
    visited = torch.rand(256, 6)
    novel = torch.rand(256, 6) + 3.0
    start = rnd.intrinsic(visited).mean().item()
    for _ in range(300):
        rnd.train_step(visited)
    after = rnd.intrinsic(visited).mean().item()
    assert after < start / 10
    assert rnd.intrinsic(novel).mean().item() > 5 * after
    assert rnd.intrinsic(visited).shape == (256, 1)


@pytest.mark.parametrize("name", list(ALL_VARIANTS))
def test_every_variant_trains_a_few_hundred_steps(tmp_path, name):
    cfg = tiny(name, steps=70)
    records = run(cfg, StopRule(min_episodes=3), RunPaths.of(cfg, tmp_path, tmp_path / "ck"))
    assert len(records) == 3 and sum(r["steps"] for r in records) > 64  # updates ran
    v = variant(name)
    for r in records:
        assert r["outcome"] in ("success", "failure", "collision")
        assert r["interventions"] <= r["projections"] <= r["steps"]
        if v.algo != "cpo" and v.filter != "shield":  # each infeasible step, by its conflict
            assert sum(r["conflicts"].values()) == r["infeasible_steps"]
        if v.filter is None:
            assert r["projections"] == 0 and r["infeasible_steps"] == 0
    assert (tmp_path / "records" / slug(name) / "seed0.jsonl").exists()


def test_variant_names_and_errors():
    assert variant("lfd+ssa+rl").name == "LfD+SSA+RL"
    assert (
        variant("Adapted SSA+RL").lfd is False
        and variant("adapted ssa + rl").filter == "adapted_ssa"
    )
    with pytest.raises(ValueError, match="unknown variant 'SSA'"):
        variant("SSA")


def test_threshold_episode_is_the_first_full_window():
    rule = StopRule(until_threshold=True, threshold=1900.0, window=3, max_episodes=10)
    assert threshold_episode([2000, 2000, 1000, 2000, 2000, 2000], rule) == 6
    assert threshold_episode([2000, 2000], rule) is None
    assert not rule.done([2000.0] * 5) and rule.done([2000.0] * 50)


def test_an_in_process_run_leaves_the_floating_point_mode_alone(tmp_path):
    cfg = tiny("SSA+RL", steps=20)
    run(cfg, StopRule(min_episodes=1), RunPaths.of(cfg, tmp_path, tmp_path / "ck"))
    assert np.float64(5e-324) * np.float64(1.0) != 0.0  # subnormals still exist


def test_a_record_counts_each_infeasible_step_by_its_conflict(monkeypatch, tmp_path):
    """``conflicts`` counts the infeasible steps by how many obstacles their conflict
    (the wrapper's ``info["conflict"]``) holds; the counts sum to ``infeasible_steps``."""
    import envs.wrappers
    from safefilter import BoundLabel, Conflict, RowLabel

    cfg = tiny("SSA+RL", steps=40)
    real = envs.wrappers.SafetyFilterWrapper.step
    pocket = Conflict(
        (RowLabel("phi", 0, 0, 0), RowLabel("phi", 0, 0, 3), BoundLabel("u_max", 1)),
        np.eye(3, 2), -np.ones(3), np.ones(3),
    )  # fmt: skip
    calls = []

    def every_third_step_infeasible(self, action):
        out = real(self, action)
        calls.append(1)
        if len(calls) % 3 == 0:
            out[4].update(filter_status="infeasible", conflict=pocket)
        return out

    monkeypatch.setattr(envs.wrappers.SafetyFilterWrapper, "step", every_third_step_infeasible)
    r = run(cfg, StopRule(min_episodes=1), RunPaths.of(cfg, tmp_path, tmp_path / "ck"))[0]
    assert r["infeasible_steps"] == r["steps"] // 3 > 0
    assert r["conflicts"] == {"2": r["infeasible_steps"]}


def test_an_episode_recorded_before_conflicts_were_counted_is_the_same_episode():
    from rl.records import same_episode

    old = {"episode": 3, "steps": 10, "infeasible_steps": 2, "wall_time": 1.0}
    new = {**old, "conflicts": {"2": 2}, "wall_time": 2.0}
    assert same_episode(new, old) and same_episode(old, new)
    assert not same_episode(new, {**new, "conflicts": {"3": 2}})
    assert not same_episode(new, {**old, "steps": 11, "conflicts": {"2": 2}})
