"""The two TD3 differences from the authors' code most likely to move the tables, as
options: the standard learner keeps its config hash, the options change the target."""

import json
from pathlib import Path

import torch

from rl import RunConfig, RunPaths
from rl.config import TD3Config
from rl.experiments import _configs, build_parser
from rl.td3 import TD3, Batch

ROOT = Path(__file__).resolve().parents[1]


def test_the_standard_learner_keeps_the_committed_records_hash():
    header = json.loads((ROOT / "results/records/ssa-rl/seed0.jsonl").open().readline())
    assert RunConfig(variant="SSA+RL", seed=0).config_hash() == header["header"]["config_hash"]
    ablated = RunConfig(variant="SSA+RL", seed=0, td3=TD3Config(bootstrap_terminal=True))
    assert ablated.config_hash() != header["header"]["config_hash"]
    assert RunConfig.from_dict(ablated.to_dict()) == ablated


def batch(n=512, terminated=1.0):
    g = torch.Generator().manual_seed(0)
    return Batch(
        torch.randn(n, 6, generator=g), torch.zeros(n, 2), torch.ones(n, 1),
        torch.randn(n, 6, generator=g), torch.full((n, 1), terminated),
    )  # fmt: skip


def test_bootstrap_terminal_keeps_the_target_going_through_a_collision():
    torch.manual_seed(0)
    standard = TD3(6, 2, TD3Config(hidden=16))
    authors = TD3(6, 2, TD3Config(hidden=16, bootstrap_terminal=True))
    authors.critic_target.load_state_dict(standard.critic_target.state_dict())
    authors.actor_target.load_state_dict(standard.actor_target.state_dict())
    b = batch()
    assert torch.equal(standard.td_target(b), b.reward)  # terminated: no bootstrap
    assert not torch.allclose(authors.td_target(b), b.reward)


def test_absolute_target_noise_sends_target_actions_to_the_corners():
    captured = {}

    class Spy(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, obs, act):
            captured["act"] = act
            return self.inner(obs, act)

    for absolute in (False, True):
        torch.manual_seed(0)
        agent = TD3(6, 2, TD3Config(hidden=16, absolute_target_noise=absolute), action_scale=0.005)
        agent.critic_target = Spy(agent.critic_target)
        agent.td_target(batch(terminated=0.0))
        corners = (captured["act"].abs() == 1.0).float().mean().item()
        assert (corners > 0.9) if absolute else (corners < 0.1), (absolute, corners)


def test_ablations_get_their_own_folder_and_cli_flags(tmp_path):
    args = build_parser().parse_args(
        ["safety", "--variants", "SSA+RL", "--seeds", "0", "--bootstrap-terminal"]
    )
    (cfg,) = _configs(args)
    assert cfg.td3.bootstrap_terminal and not cfg.td3.absolute_target_noise
    path = RunPaths.of(cfg, tmp_path, tmp_path / "ck").records
    assert path.parent.name == "ssa-rl-bootstrap-terminal"
