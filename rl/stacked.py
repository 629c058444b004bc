"""Many TD3 learners as one: their networks stacked, each layer one batched matmul.

:class:`StackedTD3` adopts the :class:`rl.td3.TD3` of every member of a population and
holds each network's parameters as tensors ``(slots, heads, *shape)``, weights as
``(in, out)`` so that the forward and backward matmuls need no transposed copy; the
members' own modules become views of those rows, so acting, parameter noise and
checkpoints go through the member's TD3 as in a single run. One :meth:`StackedTD3.update`
does the TD3 step of every member that has a batch: batched matmuls per layer and one
Adam call per network (the members' own step counts, the members' own moments), the
targets of the members due moved with it.

Members never share data, and what a member computes does not depend on the others: every
op is either elementwise or a per-slot matmul, and a matmul over ``s >= 2`` slots gives
each slot the bits it gives it in any other ``s >= 2`` (one slot takes another kernel on
this CPU, so a lone member is padded with an idle slot). ``tests/test_population.py``
checks that a member's run is the same alone and among others, bit for bit. The numbers
are not those of :meth:`rl.td3.TD3.update` (another kernel, another summation order): a
population run is its own computation, and its records say ``"trainer": "population"``.

Precision: ``"float32"`` (torch's kernels), ``"bfloat16"`` or ``"portable"`` (float32 in
the toolkit's own kernels, the same bits on every x86-64 CPU: :mod:`rl.portable` does the
whole update). In bfloat16 each network is
one :func:`rl.fused.mlp` (its first and output layers in C, the hidden 256x256 layer a
bfloat16 matmul (:func:`rl.fused.bmm16`) on a bfloat16 copy of that layer's weight that
Adam and the target update write whenever they write the float32 master), and Adam with
the target update is one C pass per parameter (:func:`rl.fused.adam`); Q values, TD
targets, losses, Adam's state and the master weights stay float32, since a bfloat16 Q
value of 1000 is only resolved to 4.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.optim.adam import adam as adam_step

from . import fused, portable
from .td3 import TD3, Batch

PRECISIONS = ("float32", "bfloat16", "portable")
BETAS, EPS = (0.9, 0.999), 1e-8  # torch.optim.Adam's defaults, as rl.td3 uses them


@dataclass
class _Net:
    """One network of every slot: one tensor per parameter, ``(slots, heads, *shape)``,
    and its Adam moments and step counts."""

    params: list[torch.Tensor]  # leaves the update differentiates (float32 masters)
    exp_avg: list[torch.Tensor] | None = None
    exp_avg_sq: list[torch.Tensor] | None = None
    steps: list[int] | None = None  # Adam steps taken, per slot
    low: torch.Tensor | None = None  # bfloat16: the hidden layer's weight, kept by Adam

    def weights(self, detach: bool = False) -> Weights:
        """The parameters for a forward pass; ``detach``: no gradient flows back."""
        if not detach:
            return list(self.params), self.low
        low = None if self.low is None else self.low.detach()
        return [t.detach() for t in self.params], low

    def requires_grad_(self, flag: bool) -> None:
        for t in self.params:
            t.requires_grad_(flag)
        if self.low is not None:
            self.low.requires_grad_(flag)


def _modules(agent: TD3) -> dict[str, list[nn.Module]]:
    """Each stacked network of an agent as its list of heads (parameters in order)."""
    return {
        "actor": [agent.actor.net],
        "critic": [agent.critic.head1, agent.critic.head2],
        "actor_target": [agent.actor_target.net],
        "critic_target": [agent.critic_target.head1, agent.critic_target.head2],
    }


def as_layers(
    ts: list[torch.Tensor], head: int | None = None
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(weight, bias) per linear layer of parameters ``ts`` (each ``(slots, heads, ...)``),
    batched over slots and heads (or one head): (S*H, out, in) and (S*H, 1, out)."""
    if head is not None:
        ts = [t[:, head : head + 1] for t in ts]
    flat = [t.reshape(t.shape[0] * t.shape[1], *t.shape[2:]) for t in ts]
    return [(w, b.unsqueeze(1)) for w, b in zip(flat[::2], flat[1::2], strict=True)]


Weights = tuple[list[torch.Tensor], torch.Tensor | None]
"""A network's forward parameters: float32 ``(slots, heads, ...)`` tensors, and in
bfloat16 the hidden layer's weight as a bfloat16 copy (the leaf its gradient goes to)."""


def mlp_forward(weights: Weights, x: torch.Tensor, head: int | None = None) -> torch.Tensor:
    """The stacked two-hidden-layer ReLU MLP on ``x`` (slots*heads, B, in): float32
    ``torch.baddbmm`` per layer, or in bfloat16 :func:`rl.fused.mlp`."""
    ts, low = weights
    layers = as_layers(ts, head)
    if low is None:
        for w, b in layers[:-1]:
            x = torch.relu(torch.baddbmm(b, x, w))
        w, b = layers[-1]
        return torch.baddbmm(b, x, w)
    w16 = low if head is None else low[:, head : head + 1]
    return fused.mlp(layers, w16.flatten(0, 1), x)


class StackedTD3:
    """The TD3 learners of ``agents`` (one per member, same sizes and config) as one."""

    def __init__(
        self, agents: Sequence[TD3], generators: Sequence[torch.Generator], dtype: str
    ) -> None:
        if dtype not in PRECISIONS:
            raise ValueError(f"dtype must be one of {PRECISIONS}; got {dtype!r}.")
        if not agents or len(agents) != len(generators):
            raise ValueError("StackedTD3 needs one generator per agent, and some agents.")
        self.agents, self.generators = list(agents), list(generators)
        self.cfg, self.low = agents[0].cfg, dtype == "bfloat16"
        self.portable = dtype == "portable"
        if self.low:  # built (or found) now: no compiler stops a run before it starts
            fused.library()
        if self.portable:
            portable.library()
        self.slots = max(2, len(agents))  # a single slot would take another matmul kernel
        self.nets: dict[str, _Net] = {}
        for name, heads in _modules(agents[0]).items():
            shapes = [tuple(p.shape)[::-1] for p in heads[0].parameters()]  # weights (in, out)
            self.nets[name] = _Net([torch.zeros(self.slots, len(heads), *sh) for sh in shapes])
        for name in ("actor", "critic"):
            net = self.nets[name]
            net.exp_avg = [torch.zeros_like(t) for t in net.params]
            net.exp_avg_sq = [torch.zeros_like(t) for t in net.params]
            net.steps = [0] * self.slots
        for slot, agent in enumerate(self.agents):
            self._adopt(slot, agent)
        for net in self.nets.values():
            for t in net.params:  # an idle slot holds a copy of the first, never stepped
                t[len(self.agents) :] = t[:1]
            if self.low:  # from now on Adam (or the target update) writes it
                net.low = net.params[2].detach().to(torch.bfloat16)
        self.nets["actor"].requires_grad_(True)
        self.nets["critic"].requires_grad_(True)

    # -- members in and out ---------------------------------------------------------
    def _adopt(self, slot: int, agent: TD3) -> None:
        """Copy an agent's parameters and Adam state into ``slot``, then make its modules
        views of the slot (so the agent acts with what the stack learns)."""
        opts = {"actor": agent.actor_opt, "critic": agent.critic_opt}
        for name, heads in _modules(agent).items():
            net = self.nets[name]
            for h, module in enumerate(heads):
                named = list(module.named_parameters())
                for j, (pname, p) in enumerate(named):
                    view = _row(net.params[j].data, slot, h)
                    view.copy_(p.detach())
                    st = opts[name].state.get(p) if name in opts else None
                    if st:
                        _row(net.exp_avg[j], slot, h).copy_(st["exp_avg"])  # type: ignore[index]
                        _row(net.exp_avg_sq[j], slot, h).copy_(st["exp_avg_sq"])  # type: ignore[index]
                        net.steps[slot] = int(st["step"])  # type: ignore[index]
                    _set_param(module, pname, view)
        # the member's optimisers are emptied: the stack holds their state until export
        for opt, module in ((agent.actor_opt, agent.actor), (agent.critic_opt, agent.critic)):
            opt.param_groups[0]["params"] = list(module.parameters())
            opt.state.clear()
        agent._online_params = [*agent.critic.parameters(), *agent.actor.parameters()]
        agent._target_params = [*agent.critic_target.parameters(), *agent.actor_target.parameters()]

    def export(self, slot: int) -> None:
        """Write the slot's Adam state into its agent's optimisers (copies), so that the
        agent's ``state_dict`` is a single run's checkpoint of the member."""
        agent = self.agents[slot]
        for name, opt in (("actor", agent.actor_opt), ("critic", agent.critic_opt)):
            net = self.nets[name]
            opt.state.clear()
            assert net.steps is not None
            if net.steps[slot] == 0:
                continue  # never stepped: torch's Adam has no state yet either
            for h, module in enumerate(_modules(agent)[name]):
                for j, p in enumerate(module.parameters()):
                    opt.state[p] = {
                        "step": torch.tensor(float(net.steps[slot])),
                        "exp_avg": _row(net.exp_avg[j], slot, h).clone(),  # type: ignore[index]
                        "exp_avg_sq": _row(net.exp_avg_sq[j], slot, h).clone(),  # type: ignore[index]
                    }

    # -- acting -------------------------------------------------------------------------
    def act(self, slots: Sequence[int], obs: Sequence[np.ndarray]) -> dict[int, np.ndarray]:
        """The actions of the listed members' actors at ``obs``, by slot, computed for all
        of them in one call where the precision allows it (portable: the same bits as each
        member's own :meth:`rl.td3.TD3.act`); an empty dict where each member acts alone."""
        if not self.portable or not slots:
            return {}
        out = portable.act_stacked(self.nets["actor"].params, list(slots), obs)
        return dict(zip(slots, out, strict=True))

    # -- one update of every member with a batch ----------------------------------------
    def update(self, batches: Sequence[Batch | None]) -> None:
        """One TD3 step for every member whose entry is a batch (``None``: no update)."""
        cfg, s = self.cfg, self.slots
        learn = [i for i, b in enumerate(batches) if b is not None]
        if not learn:
            return
        b = _stack(batches, s)
        for i in learn:
            self.agents[i].updates += 1
        due = [i for i in learn if self.agents[i].updates % cfg.policy_delay == 0]
        if self.portable:
            portable.update(self, b, learn, due)
            return
        target = self._td_target(b, learn)
        critic = self.nets["critic"]
        q = self._critic(critic.weights(), b.obs, b.act)  # (slots, 2, B, 1)
        per_member = (q - target.unsqueeze(1)).square().mean(dim=(2, 3)).sum(dim=1)
        (per_member * _mask(learn, s)).sum().backward()
        # each target of the due members moves (target <- (1 - tau) target + tau online)
        # right after its own network's step; TD3 moves both after the actor's step, and
        # nothing in between reads the critic's target, so the numbers are the same
        self._adam("critic", learn, cfg.critic_lr, due)
        if due:  # the actor's step, through the stepped critic (no gradient to it)
            act = torch.tanh(mlp_forward(self.nets["actor"].weights(), b.obs))
            q1 = self._critic(critic.weights(detach=True), b.obs, act, head=0)[:, 0]
            (-(q1.mean(dim=(1, 2)) * _mask(due, s)).sum()).backward()
            self._adam("actor", due, cfg.actor_lr, due)

    @staticmethod
    def _critic(
        weights: Weights, obs: torch.Tensor, act: torch.Tensor, head: int | None = None
    ) -> torch.Tensor:
        """Q of every slot (both heads, or one) with critic parameters ``weights``,
        shape (slots, heads, B, 1)."""
        s, batch = obs.shape[0], obs.shape[1]
        heads = 2 if head is None else 1
        sa = torch.cat([obs, act], dim=2).unsqueeze(1).expand(s, heads, batch, -1)
        out = mlp_forward(weights, sa.reshape(s * heads, batch, -1), head)
        return out.view(s, heads, batch, 1)

    @torch.no_grad()
    def _td_target(self, b: Batch, learn: list[int]) -> torch.Tensor:
        cfg = self.cfg
        noise = torch.zeros_like(b.act)
        for i in learn:  # each member's own stream, as its single run draws it
            agent = self.agents[i]
            std, clip = cfg.policy_noise, cfg.noise_clip
            if cfg.absolute_target_noise:
                std, clip = std / agent.action_scale, clip / agent.action_scale
            draw = torch.randn(b.act.shape[1:], generator=self.generators[i])
            noise[i] = (draw * std).clamp(-clip, clip)
        next_act = torch.tanh(mlp_forward(self.nets["actor_target"].weights(), b.next_obs))
        next_act = (next_act + noise).clamp(-1.0, 1.0)
        q_t = self._critic(self.nets["critic_target"].weights(), b.next_obs, next_act)
        go_on = 1.0 if cfg.bootstrap_terminal else (1.0 - b.terminated)
        return b.reward + cfg.discount * go_on * torch.min(q_t[:, 0], q_t[:, 1])

    def _adam(self, name: str, slots: list[int], lr: float, due: list[int]) -> None:
        """Adam on the given slots' rows (each slot with its own step count), then the
        target update of the ``due`` ones; clears the gradients. float32: torch's fused
        Adam; bfloat16: :func:`rl.fused.adam`, which also writes the bfloat16 copies."""
        net, target = self.nets[name], self.nets[f"{name}_target"]
        assert net.exp_avg is not None and net.exp_avg_sq is not None and net.steps is not None
        if self.low:
            fused.adam(net, target, slots, due, lr, self.cfg.tau, BETAS, EPS)
        else:
            self._torch_adam(net, slots, lr)
            with torch.no_grad():
                src, dst = net.params, target.params
                if len(due) == self.slots:
                    torch._foreach_lerp_(dst, src, self.cfg.tau)
                elif due:
                    rows = [(d[i], c[i]) for d, c in zip(dst, src, strict=True) for i in due]
                    torch._foreach_lerp_([d for d, _ in rows], [c for _, c in rows], self.cfg.tau)
        for i in slots:
            net.steps[i] += 1
        for t in net.params:
            t.grad = None
        if net.low is not None:
            net.low.grad = None

    @staticmethod
    def _torch_adam(net: _Net, slots: list[int], lr: float) -> None:
        assert net.exp_avg is not None and net.exp_avg_sq is not None and net.steps is not None
        rows = [(j, i) for j in range(len(net.params)) for i in slots]
        grads = [t.grad for t in net.params]
        with torch.no_grad():
            adam_step(
                [net.params[j].data[i] for j, i in rows],
                [grads[j][i] for j, i in rows],  # type: ignore[index]
                [net.exp_avg[j][i] for j, i in rows],
                [net.exp_avg_sq[j][i] for j, i in rows],
                [],
                [torch.tensor(float(net.steps[i])) for _, i in rows],  # torch counts them up
                fused=True,
                amsgrad=False,
                beta1=BETAS[0],
                beta2=BETAS[1],
                lr=lr,
                weight_decay=0.0,
                eps=EPS,
                maximize=False,
            )


def _row(t: torch.Tensor, slot: int, head: int) -> torch.Tensor:
    """A member's tensor in the module's shape: weights are stacked as (in, out)."""
    v = t[slot, head]
    return v.t() if v.dim() == 2 else v


def _set_param(module: nn.Module, dotted: str, view: torch.Tensor) -> None:
    owner_path, _, leaf = dotted.rpartition(".")
    owner = module.get_submodule(owner_path) if owner_path else module
    setattr(owner, leaf, nn.Parameter(view, requires_grad=False))


def _mask(slots: list[int], n: int) -> torch.Tensor:
    out = torch.zeros(n)
    out[slots] = 1.0
    return out


def _stack(batches: Sequence[Batch | None], slots: int) -> Batch:
    """The members' batches as (slots, B, .) tensors; zeros where a member has none."""
    some = next(b for b in batches if b is not None)
    fields = list(Batch.__dataclass_fields__)
    out = []
    for f in fields:
        like = getattr(some, f)
        rows = [getattr(b, f) if b is not None else torch.zeros_like(like) for b in batches]
        rows += [torch.zeros_like(like)] * (slots - len(rows))
        out.append(torch.stack(rows))
    return Batch(*out)
