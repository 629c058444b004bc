"""TD3 (Fujimoto, van Hoof and Meger 2018): actor, twin critics, targets, delayed updates.

Actions are in normalised units, ``[-1, 1]`` per axis (the actor ends in tanh); the
environment's action is ``max_action`` times that. The critics see normalised actions
too, so the learner is the same whatever the environment's units (the paper's policy
range is +-0.005). The target smoothing noise is a fraction of the action range, as
TD3's paper states it; the authors' code adds it in the environment's units (std 0.2
against actions of +-0.005), which ``TD3Config.absolute_target_noise`` reproduces, and
bootstraps through terminal transitions (``TD3Config.bootstrap_terminal``); their
critics also see raw, not normalised, actions (results/README.md lists the differences).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import TD3Config


def mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    """Two ReLU hidden layers of ``hidden`` units, then a linear output layer."""
    return nn.Sequential(
        nn.Linear(inputs, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, outputs),
    )


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class Critic(nn.Module):
    """Two Q heads; ``q1`` alone drives the actor."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.head1 = mlp(obs_dim + act_dim, hidden, 1)
        self.head2 = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, act], dim=1)
        return self.head1(sa), self.head2(sa)

    def q1(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.head1(torch.cat([obs, act], dim=1))


@dataclass
class Batch:
    """Transitions as tensors; ``reward`` is what the learner maximises."""

    obs: torch.Tensor
    act: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


class TD3:
    """The learner. ``update`` is one TD3 step on a batch; ``act`` the deterministic policy."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        cfg: TD3Config,
        device: str = "cpu",
        action_scale: float = 1.0,
    ) -> None:
        self.cfg, self.device = cfg, torch.device(device)
        self.action_scale = float(action_scale)
        """The environment's action per normalised unit (for absolute target noise)."""
        self.actor = Actor(obs_dim, act_dim, cfg.hidden).to(self.device)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, fused=True)
        self.critic = Critic(obs_dim, act_dim, cfg.hidden).to(self.device)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, fused=True)
        self.updates = 0
        self.portable = False
        """Act with :func:`rl.portable.act` (a portable population member does)."""
        self._online_params: list[torch.Tensor] = [
            *self.critic.parameters(),
            *self.actor.parameters(),
        ]
        self._target_params: list[torch.Tensor] = [
            *self.critic_target.parameters(),
            *self.actor_target.parameters(),
        ]

    def act(self, obs: np.ndarray, actor: nn.Module | None = None) -> np.ndarray:
        """The (normalised) action of ``actor`` (default: the learner's) at ``obs``."""
        if self.portable:  # no autograd to switch off: torch computes nothing here
            from .portable import act

            return act((actor or self.actor).net, obs)  # type: ignore[union-attr, arg-type]
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(1, -1)
            return (actor or self.actor)(x)[0].cpu().numpy().astype(np.float64)

    @torch.no_grad()
    def td_target(self, b: Batch) -> torch.Tensor:
        """r + gamma (1 - terminated) min(Q1', Q2')(s', smoothed pi'(s')).

        Only ``terminated`` (a collision, the goal) stops the bootstrap; a transition cut
        by the time limit is stored with terminated = 0 and bootstraps like any other.
        """
        cfg = self.cfg
        # Target policy smoothing: clipped noise on the target actor's action
        std, clip = cfg.policy_noise, cfg.noise_clip
        if cfg.absolute_target_noise:  # the authors': in the environment's units
            std, clip = std / self.action_scale, clip / self.action_scale
        noise = (torch.randn_like(b.act) * std).clamp(-clip, clip)
        next_act = (self.actor_target(b.next_obs) + noise).clamp(-1.0, 1.0)
        # Clipped double Q: the smaller of the two target critics
        q1_t, q2_t = self.critic_target(b.next_obs, next_act)
        go_on = 1.0 if cfg.bootstrap_terminal else (1.0 - b.terminated)
        return b.reward + cfg.discount * go_on * torch.min(q1_t, q2_t)

    def update(self, b: Batch) -> dict[str, float]:
        cfg = self.cfg
        self.updates += 1
        target = self.td_target(b)
        # Critic regression on both heads
        q1, q2 = self.critic(b.obs, b.act)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        info = {"critic_loss": critic_loss.item()}
        # Delayed policy updates, then Polyak averaging of both targets
        if self.updates % cfg.policy_delay == 0:
            self.critic.requires_grad_(False)  # the actor's step needs no critic gradient
            actor_loss = -self.critic.q1(b.obs, self.actor(b.obs)).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            self.critic.requires_grad_(True)
            with torch.no_grad():  # target <- (1 - tau) target + tau online, all at once
                torch._foreach_lerp_(self._target_params, self._online_params, cfg.tau)
            info["actor_loss"] = actor_loss.item()
        return info

    def state_dict(self) -> dict[str, object]:
        return {
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "actor_target", "actor_opt", "critic", "critic_target", "critic_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])
