"""Exploration: parameter space noise (PSN) and random network distillation (RND)."""

from __future__ import annotations

import copy

import torch
from torch import nn

from .td3 import mlp


def perturbed_copy(
    actor: nn.Module, std: float, generator: torch.Generator, portable: bool = False
) -> nn.Module:
    """PSN (Plappert et al. 2018): a copy of ``actor`` with N(0, std^2) added to every weight.

    Drawn once per episode; the copy acts for the whole episode, the learner trains the
    original. Its weights are contiguous whatever the original's layout: a population
    member's weights are transposed views of the stack (a member draws its first episode
    after a resume before it joins the stack), and a matmul's bits depend on the layout.
    ``portable``: the draws of :func:`rl.portable.standard_normal` (the same on every CPU),
    not ``torch.randn``'s.
    """
    noisy = copy.deepcopy(actor)
    with torch.no_grad():
        for p in noisy.parameters():
            p.data = p.data.contiguous()
            if portable:
                from .portable import standard_normal

                draw = standard_normal(tuple(p.shape), generator)
            else:
                draw = torch.randn(p.shape, generator=generator, dtype=p.dtype)
            p.add_(draw * std)
    return noisy


class RND(nn.Module):
    """Random network distillation (Burda et al. 2019).

    A fixed random ``target`` network and a ``predictor`` trained to match it on visited
    states; the intrinsic reward of a state is the summed squared prediction error, which
    falls as the state is revisited.
    """

    def __init__(self, obs_dim: int, hidden: int = 128, out: int = 64, lr: float = 3e-4) -> None:
        super().__init__()
        self.target = mlp(obs_dim, hidden, out)
        self.predictor = mlp(obs_dim, hidden, out)
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.opt = torch.optim.Adam(self.predictor.parameters(), lr=lr)

    def intrinsic(self, obs: torch.Tensor) -> torch.Tensor:
        """Summed squared prediction error per row, shape (N, 1); no gradient."""
        with torch.no_grad():
            return ((self.predictor(obs) - self.target(obs)) ** 2).sum(dim=1, keepdim=True)

    def train_step(self, obs: torch.Tensor) -> float:
        """One Adam step of the predictor on a batch of visited states."""
        loss = ((self.predictor(obs) - self.target(obs)) ** 2).sum(dim=1).mean()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return loss.item()

    def full_state(self) -> dict[str, object]:
        return {"nets": self.state_dict(), "opt": self.opt.state_dict()}

    def load_full_state(self, state: dict) -> None:
        self.load_state_dict(state["nets"])
        self.opt.load_state_dict(state["opt"])
