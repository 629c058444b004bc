"""CPO on a task whose unconstrained optimum breaks the cost limit; its parts checked."""

import numpy as np
import pytest
import torch

from rl.cpo import (
    CPO,
    CPOConfig,
    collect,
    conjugate_gradient,
    discounted,
    gae,
    random_subproblem,
    subproblem_optimum,
)


def bandit(generator_seed: int = 0):
    """10-step episodes, obs (t / 10), reward -(a - 1)^2, cost 1 whenever a > 0: the reward
    wants a = 1 (cost 10 per episode), the limit allows 2 per episode."""
    state = {"t": 0}

    def reset():
        state["t"] = 0
        return np.array([0.0])

    def step(a):
        state["t"] += 1
        a = float(a[0])
        return np.array([state["t"] / 10]), -((a - 1.0) ** 2), float(a > 0), False, state["t"] >= 10

    return reset, step


def train(limit, updates=40, seed=0):
    torch.manual_seed(seed)
    agent = CPO(1, 1, CPOConfig(cost_limit=limit, max_kl=0.02))
    gen = torch.Generator().manual_seed(seed)
    reset, step = bandit()
    costs, cases = [], []
    for _ in range(updates):
        batch, summary = collect(agent, reset, step, episodes=40, generator=gen)
        info = agent.update(batch)
        costs.append(np.mean([s["cost"] for s in summary]))
        cases.append(info["case"])
    return costs, cases, agent


@pytest.mark.slow
def test_cpo_keeps_the_cost_below_the_limit_where_the_unconstrained_optimum_does_not():
    constrained, cases, _ = train(limit=2.0)
    unconstrained, _, _ = train(limit=1e9)
    assert np.mean(constrained[-5:]) <= 2.0 + 0.6, constrained[-5:]
    assert np.mean(unconstrained[-5:]) > 5.0, unconstrained[-5:]
    assert "constrained" in cases or "recovery" in cases


def test_recovery_step_from_an_infeasible_start():
    torch.manual_seed(1)
    agent = CPO(1, 1, CPOConfig(cost_limit=0.5, max_kl=1e-4))
    with torch.no_grad():  # start far inside the costly region: a ~ 2, cost ~ 10 per episode
        agent.policy.mean[-1].bias.fill_(2.0)
    gen = torch.Generator().manual_seed(1)
    reset, step = bandit()
    batch, summary = collect(agent, reset, step, episodes=40, generator=gen)
    info = agent.update(batch)
    assert info["case"] == "recovery" and info["infeasible"] == 1.0
    assert info["step"] > 0 and info["surr_cost_change"] < 0  # the cost surrogate went down


@pytest.mark.slow
def test_the_dual_step_solves_cpos_subproblem():
    """Where the linearised constraint binds or may bind (the cases a trust-region step
    has to get right), (v - nu w) / lam with CPO._dual's (lam, nu) is the subproblem's
    optimum: checked against a generic solver on random instances (curvature H too)."""
    rng = np.random.default_rng(0)
    delta, checked = 0.01, 0
    for _ in range(150):
        p = random_subproblem(rng)
        g, b, c, hess, v, w = (p[k] for k in ("g", "b", "c", "hess", "v", "w"))
        q, r, s = p["q"], p["r"], p["s"]
        if (c > 0 and c * c / s > 2 * delta) or (c < 0 and 2 * delta - c * c / s < 0):
            continue  # recovery, or the whole trust region feasible: no dual to solve
        lam, nu = CPO._dual(q, r, s, c, delta)
        step = (v - nu * w) / lam
        want = subproblem_optimum(g, b, c, hess, delta)
        if want is None:
            continue  # the generic solver found no feasible point: nothing to compare
        assert np.allclose(step, want, atol=1e-6), (q, r, s, c)
        checked += 1
    assert checked > 100


def test_conjugate_gradient_matches_a_direct_solve():
    g = torch.Generator().manual_seed(0)
    m = torch.randn(12, 12, generator=g, dtype=torch.float64)
    a = m @ m.T + 12 * torch.eye(12, dtype=torch.float64)
    b = torch.randn(12, generator=g, dtype=torch.float64)
    x = conjugate_gradient(lambda v: a @ v, b, iters=50)
    torch.testing.assert_close(x, torch.linalg.solve(a, b), rtol=1e-8, atol=1e-10)


def test_gae_terminal_and_truncated():
    r, v = np.array([1.0, 1.0]), np.array([0.5, 0.5])
    adv, ret = gae(r, v, last=0.0, gamma=0.9, lam=1.0)  # terminal: no bootstrap
    np.testing.assert_allclose(ret, discounted(r, 0.9))
    adv_t, ret_t = gae(r, v, last=2.0, gamma=0.9, lam=1.0)  # truncated: V(s_T) = 2
    np.testing.assert_allclose(ret_t, [1 + 0.9 * 1 + 0.81 * 2, 1 + 0.9 * 2])
    assert adv_t[0] == pytest.approx(ret_t[0] - 0.5)


@pytest.mark.parametrize(
    "obs_normalize, batch_steps", [(False, 0), (True, 0), (False, 90)], ids=["", "obsnorm", "steps"]
)  # 90 steps: this seed's batch is three episodes along when the first run stops
def test_cpo_runs_through_the_runner_and_resumes_exactly(tmp_path, obs_normalize, batch_steps):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from dataclasses import replace

    from rl_helpers import tiny

    from rl.config import CPOSettings, StopRule
    from rl.runner import RunPaths, run

    settings = CPOSettings(
        episodes_per_update=2, obs_normalize=obs_normalize, batch_steps=batch_steps
    )
    cfg = replace(tiny("CPO", steps=60), cpo=settings)
    full = run(cfg, StopRule(min_episodes=5), RunPaths.of(cfg, tmp_path / "a", tmp_path / "ack"))
    assert len(full) == 5 and all(r["interventions"] == 0 for r in full)
    paths = RunPaths.of(cfg, tmp_path / "b", tmp_path / "bck")
    run(cfg, StopRule(min_episodes=3), paths, checkpoint_seconds=0)  # stops with 1 pending
    resumed = run(cfg, StopRule(min_episodes=5), paths)

    def strip(records):
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]

    assert strip(resumed) == strip(full)
    assert "cpo" in cfg.to_dict() and "cpo" not in tiny("SSA+RL").to_dict()


def test_the_omnisafe_preset_is_its_own_run_and_keeps_the_old_hashes(tmp_path):
    import json
    from dataclasses import replace
    from pathlib import Path

    from rl.config import CPOSettings, RunConfig, StopRule
    from rl.cpo import CPOConfig
    from rl.cpo_runner import CPOTrainer
    from rl.runner import RunPaths, run
    from rl.tables import load_runs

    committed = Path(__file__).parent.parent / "results/records/cpo/seed0.jsonl"
    header = json.loads(committed.open().readline())["header"]
    assert RunConfig.from_dict(header["config"]).config_hash() == header["config_hash"]
    ours = RunConfig(variant="CPO", seed=3, max_episode_steps=40)
    ref = replace(ours, cpo=CPOSettings(preset="omnisafe"))
    assert ours.config_hash() != ref.config_hash()
    constants = CPOTrainer(ref).agent.cfg
    assert (constants.init_log_std, constants.lam, constants.cg_iters) == (0.0, 0.95, 15)
    assert constants.standardize_cost_adv and CPOConfig.preset("ours") == CPOConfig()
    assert float(CPOTrainer(ref).agent.policy.log_std.detach()[0]) == 0.0
    paths = RunPaths.of(ref, tmp_path, tmp_path / "ck")
    assert paths.records.parent.name == "cpo-omnisafe"
    run(ref, StopRule(min_episodes=1), paths)
    assert list(load_runs(tmp_path)) == ["CPO (omnisafe)"]
    with pytest.raises(ValueError, match="preset must be one of"):
        CPOSettings(preset="sb3")


def test_standardised_cost_advantages_change_the_step():
    from rl.cpo import CPO, CPOConfig

    steps = []
    for flag in (False, True):
        torch.manual_seed(0)
        agent = CPO(6, 2, CPOConfig(standardize_cost_adv=flag))
        g = torch.Generator().manual_seed(1)
        n = 200
        obs, act = torch.randn(n, 6, generator=g), torch.randn(n, 2, generator=g)
        with torch.no_grad():
            logp = agent.policy.dist(obs).log_prob(act).sum(-1)
        adv_c = 5.0 * torch.randn(n, generator=g)
        from rl.cpo import Batch

        b = Batch(obs, act, logp, torch.randn(n, generator=g), adv_c, torch.zeros(n),
                  torch.zeros(n), episode_cost=2.0, episode_length=100.0)  # fmt: skip
        before = agent._flat().clone()
        agent.update(b)
        steps.append(agent._flat() - before)
    assert not torch.equal(steps[0], steps[1])


def test_the_observation_normaliser_is_a_running_standardisation():
    from rl.cpo import ObsNormalizer

    rng = np.random.default_rng(0)
    xs = rng.normal([0.5, 0.0], [0.2, 0.001], size=(300, 2))  # the second nearly constant
    norm = ObsNormalizer(2)
    out = [norm(x) for x in xs]
    np.testing.assert_array_equal(out[0], xs[0])  # the first as it is
    for n in (2, 50, 300):  # each one by the statistics of all so far, itself included
        mean, std = xs[:n].mean(axis=0), xs[:n].std(axis=0, ddof=1)
        want = (xs[n - 1] - mean) / np.maximum(std, 1e-2)
        np.testing.assert_allclose(out[n - 1], want, rtol=1e-10, atol=1e-12)
    fresh = ObsNormalizer(2)
    fresh.load(norm.state())
    np.testing.assert_array_equal(fresh(xs[0]), norm(xs[0]))  # the same state goes on alike


def test_observation_normalisation_is_its_own_run_row_and_keeps_the_old_hashes(tmp_path):
    from dataclasses import replace

    from rl.config import CPOSettings, RunConfig
    from rl.cpo_runner import CPOTrainer
    from rl.runner import RunPaths
    from rl.tables import load_runs

    ref = RunConfig(variant="CPO", seed=3, max_episode_steps=40, cpo=CPOSettings(preset="omnisafe"))
    normed = replace(ref, cpo=CPOSettings(preset="omnisafe", obs_normalize=True))
    assert "obs_normalize" not in ref.to_dict()["cpo"]  # the runs before it keep their hashes
    assert normed.config_hash() != ref.config_hash()
    assert CPOTrainer(normed).norm is not None and CPOTrainer(ref).norm is None
    paths = RunPaths.of(normed, tmp_path, tmp_path / "ck")
    assert paths.records.parent.name == "cpo-omnisafe-obsnorm"
    from rl.config import StopRule
    from rl.runner import run

    run(normed, StopRule(min_episodes=1), paths)
    assert list(load_runs(tmp_path)) == ["CPO (omnisafe) (obs normalised)"]
    per_episode = replace(ref, cpo=CPOSettings(preset="omnisafe", episode_constraint=True))
    assert "episode_constraint" not in ref.to_dict()["cpo"]
    assert len({per_episode.config_hash(), normed.config_hash(), ref.config_hash()}) == 3
    assert CPOTrainer(per_episode).agent.cfg.episode_constraint
    assert RunPaths.of(per_episode, tmp_path, tmp_path).records.parent.name == "cpo-omnisafe-epcost"


def test_the_episode_constraint_is_the_per_step_one_times_the_episode_length():
    from dataclasses import replace as dc_replace

    torch.manual_seed(0)
    agent = CPO(1, 1, CPOConfig(cost_limit=0.5))
    batch = collect(agent, *bandit(), episodes=4, generator=torch.Generator().manual_seed(0))[0]
    batch = dc_replace(batch, episode_cost=2.5, episode_length=200.0)
    per_step = agent.update(batch)["c"]
    agent2 = CPO(1, 1, CPOConfig(cost_limit=0.5, episode_constraint=True))
    agent2.policy.load_state_dict(agent.policy.state_dict())
    assert agent2.update(batch)["c"] == pytest.approx(per_step * 200.0) == pytest.approx(2.0)


def test_a_batch_of_steps_updates_once_its_whole_episodes_reach_it(tmp_path):
    from dataclasses import replace

    from rl.config import CPOSettings, RunConfig, StopRule
    from rl.cpo_runner import CPOTrainer
    from rl.runner import RunPaths, run
    from rl.tables import load_runs

    every5 = RunConfig(variant="CPO", seed=3, max_episode_steps=40)
    cfg = replace(every5, cpo=CPOSettings(batch_steps=100))
    trainer = CPOTrainer(cfg)
    sizes, update = [], trainer.agent.update
    trainer.agent.update = lambda b: (sizes.append(b.obs.shape[0]), update(b))[1]
    lengths = [trainer.run_episode()["steps"] for _ in range(12)]
    want, acc = [], 0
    for n in lengths:  # the update comes with the episode that fills the batch, whole
        acc += n
        if acc >= 100:
            want, acc = [*want, acc], 0
    assert sizes == want and len(want) >= 2
    assert sum(b.obs.shape[0] for b in trainer.pending) == acc < 100
    assert "batch_steps" not in every5.to_dict()["cpo"]  # the runs before it keep their hashes
    assert cfg.config_hash() != every5.config_hash()
    paths = RunPaths.of(cfg, tmp_path, tmp_path / "ck")
    assert paths.records.parent.name == "cpo-steps100"
    run(cfg, StopRule(min_episodes=1), paths)
    assert list(load_runs(tmp_path)) == ["CPO (100-step batches)"]
    with pytest.raises(ValueError, match="batch_steps must be >= 0"):
        CPOSettings(batch_steps=-5)
