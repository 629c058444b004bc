"""The population's portable precision: float32 TD3 whose numbers are the same on every
x86-64 CPU (AVX2, AVX-512, AMX), at whatever vector width its kernels are built for.

Every computation of the learner and the policy runs in C (``csrc/portable.c``): the
three layers of each stacked MLP forward and backward (the hidden 256x256 layer a
register-blocked matmul, its bias and ReLU inside), tanh, the TD target, Adam with the
target update, and the normal draws of target smoothing and parameter noise (Box-Muller
from 24-bit uniform integers of the member's own torch stream, with log and cos computed
from IEEE operations alone). Every multiply-add is one explicit fused multiply-add and
every sum one fixed chain (the kernels' header says which), and the library is built
with ``-ffp-contract=off``: so the bits depend on neither the CPU nor the
``-march`` the library is built for (``tests/test_portable.py`` builds it for
x86-64-v2, x86-64-v3 and the machine's own level and requires identical records).

No autograd: the backward passes are written out, and :func:`update` is three C calls
and Adam's, each running member by member (a member's forward passes and their backward
while its activations are in cache, 4% faster than every member's forward, then every
member's backward). Torch holds the tensors and does only what is exact on any CPU
(copies, the output layer's transposes); the environment, the filter (compiled for the
baseline x86-64 without ``-march``) and numpy's action noise are portable already.

``PORTABLE_MARCH`` (environment variable) builds the kernels for another instruction-set
level than the machine's (``-march=x86-64-v2``, say): the numbers do not change, only the
speed, which is how the tests check that they do not.
"""

from __future__ import annotations

import ctypes
import functools
import os
import weakref
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .fused import _cpu, build_kernels

if TYPE_CHECKING:
    from .stacked import StackedTD3, _Net
    from .td3 import Batch

_P, _I, _F, _L = ctypes.c_void_p, ctypes.c_int, ctypes.c_float, ctypes.c_int64
_SIGNATURES: dict[str, list[Any]] = {
    "pf_tanh_back": [_L, _P, _P, _P],
    "pf_normal_noise": [_L, _P, _F, _F, _P],
    "pf_normal": [_L, _P, _P],
    "pf_forward": [*[_I] * 6, *[_P] * 7, _I, *[_P] * 4],
    "pf_forward_work": [_I, _I, _I],
    "pf_step_work": [_I] * 5,
    "pf_targets": [_I, _P, *[_I] * 5, *[_P] * 4, _F, _I, *[_P] * 4],
    "pf_critic_grads": [_I, _P, *[_I] * 5, *[_P] * 3, _F, *[_P] * 3],
    "pf_actor_grads": [_I, _P, *[_I] * 5, _P, _F, *[_P] * 4],
    "pf_backward": [*[_I] * 6, *[_P] * 15],
    "pf_adam": [_I, _P, _P, _P, _P, _L, _P, _P, _P, _P, _F, _F, _F, _P, _F],
}
FLAGS = ("-O3", "-ffp-contract=off", "-fno-math-errno", "-shared", "-fPIC", "-std=gnu99")
"""No contraction of a * b + c but the kernels' own fused multiply-adds; -fno-math-errno
lets sqrt inline (it changes no result)."""


def march() -> str:
    """The instruction-set level the kernels are built for: ``$PORTABLE_MARCH`` or native."""
    return os.environ.get("PORTABLE_MARCH", "native")


@functools.cache
def _library(level: str) -> ctypes.CDLL:
    lib = build_kernels(
        "portable.c", "rl-portable/1", {"cpu": _cpu(), "march": level},
        (f"-march={level}", *FLAGS), _SIGNATURES, "portable",
    )  # fmt: skip
    lib.portable_level.restype = ctypes.c_char_p
    lib.pf_forward_work.restype = lib.pf_step_work.restype = ctypes.c_int64
    return lib


def library() -> ctypes.CDLL:
    """The compiled kernels for :func:`march` (built once into the compile cache)."""
    return _library(march())


def level() -> str:
    """What the loaded kernels multiply with ("avx2+fma", "avx512f+fma" or "fmaf")."""
    return library().portable_level().decode()


def describe() -> dict[str, str]:
    """What the kernels of this machine are built with, for a record's header: the flags
    and what they multiply with (the records' numbers do not depend on either)."""
    return {"flags": " ".join((f"-march={march()}", *FLAGS)), "level": level()}


def _p(t: torch.Tensor | np.ndarray | None) -> int | None:
    if t is None:
        return None
    return t.ctypes.data if isinstance(t, np.ndarray) else t.data_ptr()


# -- the MLP ------------------------------------------------------------------------------
class Cache:
    """A forward pass's input, activations and (contiguous) weights, for its backward."""

    def __init__(self, x: torch.Tensor, params: list[torch.Tensor], squash: bool) -> None:
        n = x.shape[0]
        w1, b1, w2, b2, w3, b3 = (t.reshape(n, *t.shape[2:]) for t in params)
        self.x, self.squash = x, squash
        self.w1, self.b1 = w1.contiguous(), b1.contiguous()
        self.w2, self.b2 = w2.contiguous(), b2.contiguous()
        self.w3t, self.b3 = w3.transpose(1, 2).contiguous(), b3.contiguous()
        self.h1 = self.h2 = self.out = torch.empty(0)


def forward(
    params: list[torch.Tensor], x: torch.Tensor, squash: bool = False, keep: bool = True
) -> Cache:
    """The stacked MLP of ``params`` (six ``(slots, heads, ...)`` tensors, weights
    ``(in, out)``; ``heads`` folded into the rows of ``x``, ``(slots * heads, B, in)``) on
    ``x``; ``cache.out`` is its output (tanh of it where ``squash``). ``keep=False``: the
    hidden activations are not kept (a forward that no backward follows; the same output)."""
    c = Cache(x.contiguous(), params, squash)
    n, batch, n_in = c.x.shape
    h1w, h2w, n_out = c.w1.shape[2], c.w2.shape[2], c.w3t.shape[1]
    lib = library()
    if keep:
        c.h1, c.h2 = torch.empty(n, batch, h1w), torch.empty(n, batch, h2w)
    c.out = torch.empty(n, batch, n_out)
    work = torch.empty(lib.pf_forward_work(h1w, h2w, int(keep)))
    lib.pf_forward(
        n, batch, n_in, h1w, h2w, n_out, _p(c.x), _p(c.w1), _p(c.b1), _p(c.w2), _p(c.b2),
        _p(c.w3t), _p(c.b3), squash, _p(c.h1) if keep else None, _p(c.h2) if keep else None,
        _p(c.out), _p(work),
    )  # fmt: skip
    return c


def backward(
    c: Cache, g_out: torch.Tensor, params: bool = True, inputs: bool = False
) -> tuple[list[torch.Tensor] | None, torch.Tensor | None]:
    """The gradients of the loss whose gradient to ``c.out`` is ``g_out``: to the six
    parameters (shaped as :func:`forward`'s rows) where ``params``, to the input where
    ``inputs``."""
    lib = library()
    n, batch, n_in = c.x.shape
    h1w, h2w, n_out = c.w1.shape[2], c.w2.shape[2], c.w3t.shape[1]
    g = g_out.contiguous()
    if c.squash:
        g_pre = torch.empty_like(g)
        lib.pf_tanh_back(g.numel(), _p(c.out), _p(g), _p(g_pre))
        g = g_pre
    grads = None
    if params:
        grads = [
            torch.empty(n, n_in, h1w), torch.empty(n, h1w), torch.empty(n, h1w, h2w),
            torch.empty(n, h2w), torch.empty(n, n_out, h2w), torch.empty(n, n_out),
        ]  # fmt: skip
    gx = torch.empty(n, batch, n_in) if inputs else None
    work = torch.empty(max(batch, h2w) * (max(h1w, h2w) + 8) + batch * (h1w + h2w))
    out: list[torch.Tensor | None] = list(grads) if grads is not None else [None] * 6
    lib.pf_backward(
        n, batch, n_in, h1w, h2w, n_out, _p(c.x), _p(c.w1), _p(c.w2), _p(c.w3t), _p(c.h1),
        _p(c.h2), _p(g), *(_p(t) for t in out), _p(gx), _p(work),
    )  # fmt: skip
    if grads is not None:
        grads[4] = grads[4].transpose(1, 2).contiguous()  # (n, h2w, n_out), as w3 is stored
    return grads, gx


# -- the draws ----------------------------------------------------------------------------
def _bits(n: int, generator: torch.Generator | None) -> torch.Tensor:
    return torch.randint(0, 1 << 24, (2 * n,), generator=generator, dtype=torch.int32)


def standard_normal(shape: tuple[int, ...], generator: torch.Generator | None) -> torch.Tensor:
    """N(0, 1) draws from ``generator``'s stream (two 24-bit integers a draw), the same
    bits on every CPU (``torch.randn``'s depend on the CPU's vector kernels)."""
    n = int(np.prod(shape))
    out, bits = torch.empty(n), _bits(n, generator)
    library().pf_normal(n, _p(bits), _p(out))
    return out.view(shape)


def smoothing_noise(
    shape: tuple[int, ...], std: float, clip: float, generator: torch.Generator,
    out: torch.Tensor | None = None,
) -> torch.Tensor:  # fmt: skip
    """TD3's target-smoothing noise, ``clamp(std * N(0, 1), -clip, clip)`` (written into
    ``out``, contiguous, where given)."""
    n = int(np.prod(shape))
    out = torch.empty(shape) if out is None else out
    assert out.is_contiguous() and out.numel() == n
    bits = _bits(n, generator)  # held through the call: C reads it
    library().pf_normal_noise(n, _p(bits), std, clip, _p(out))
    return out


# -- acting -------------------------------------------------------------------------------
class _Acting:
    """One actor's three layers as the kernels read them, and the buffers of a call.

    A population member's weights are transposed views of the stack's ``(in, out)`` rows,
    so the kernels' ``(in, out)`` layout of its first two layers is a view as well, always
    current; only its output layer is copied, at every call (the kernels read it
    ``(out, in)``). Another actor's weights (a PSN copy) are laid out once and held while
    its parameters are the same tensors, unchanged (by torch's version counter).
    """

    def __init__(self, linears: list[torch.nn.Linear], obs_dim: int) -> None:
        self.owners = [p for lin in linears for p in (lin.weight, lin.bias)]
        self.versions = [p._version for p in self.owners]
        w1, w2 = (lin.weight.detach().t() for lin in linears[:2])
        self.live = w1.is_contiguous() and w2.is_contiguous()
        self.w1, self.w2 = w1.contiguous(), w2.contiguous()
        b1, b2, b3 = (lin.bias.detach().contiguous() for lin in linears)
        w3 = linears[2].weight.detach()
        self.w3 = w3.numpy()  # (out, in): the kernels' layout, a view of the parameter
        self.w3t = np.ascontiguousarray(self.w3)
        n_in, h1w, h2w, n_out = self.w1.shape[0], self.w1.shape[1], self.w2.shape[1], w3.shape[0]
        if n_in != obs_dim:
            raise ValueError(f"the actor takes {n_in} inputs; got an observation of {obs_dim}.")
        self.x = np.empty(n_in, np.float32)
        self.out = np.empty(n_out, np.float32)
        h1, h2 = np.empty(h1w, np.float32), np.empty(h2w, np.float32)
        self.held = (b1, b2, b3, h1, h2)  # what the pointers below point into
        self.args = (
            1, 1, n_in, h1w, h2w, n_out, self.x.ctypes.data, _p(self.w1), _p(b1),
            _p(self.w2), _p(b2), self.w3t.ctypes.data, _p(b3), True, h1.ctypes.data,
            h2.ctypes.data, self.out.ctypes.data,
            _NO_WORK.ctypes.data,  # one row reads the hidden weights in place: no scratch
        )  # fmt: skip

    def current(self, linears: list[torch.nn.Linear]) -> bool:
        """Whether these are still ``linears``' parameters, as they were laid out (read
        from the modules' parameter dicts: ``Module.__getattr__`` costs more than the C
        call)."""
        owners = self.owners
        for k, lin in enumerate(linears):
            held = lin._parameters
            if held["weight"] is not owners[2 * k] or held["bias"] is not owners[2 * k + 1]:
                return False
        return self.live or [p._version for p in owners] == self.versions


_ACTING: weakref.WeakKeyDictionary[torch.nn.Module, _Acting] = weakref.WeakKeyDictionary()
"""Per actor (a copy of one is another key), its layers in the kernels' layout."""
_NO_WORK = np.zeros(1, np.float32)


def act(net: torch.nn.Sequential, obs: np.ndarray) -> np.ndarray:
    """The policy ``tanh(net(obs))`` of one actor (its three ``nn.Linear`` layers): the
    forward pass of :func:`forward` for one row, its C call made directly."""
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    held = _ACTING.get(net)
    if held is None or not held.current(linears):
        held = _ACTING[net] = _Acting(linears, int(np.size(obs)))
    np.copyto(held.x, np.ravel(obs))  # float32, rounded to nearest as a cast is
    if held.live:
        np.copyto(held.w3t, held.w3)  # the stack's output layer, as it is now
    library().pf_forward(*held.args)
    return held.out.astype(np.float64)


def act_stacked(
    params: list[torch.Tensor], slots: list[int], obs: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """:func:`act` for the listed slots of a stacked actor (``params`` as
    :func:`forward` takes them, one head) at once: each slot's row by the one-row kernels
    of :func:`act`, so the same bits; one C call where the slots are the first ones."""
    w1, b1, w2, b2, w3, b3 = (t.detach() for t in params)
    n_in, h1w, h2w, n_out = w1.shape[-2], w1.shape[-1], w2.shape[-1], w3.shape[-1]
    n = len(slots)
    x = torch.from_numpy(np.asarray(obs, dtype=np.float32).reshape(n, 1, n_in))
    w3t = w3.transpose(-1, -2).contiguous()  # (slots, 1, out, in): the kernels' layout
    h1, h2, out = torch.empty(n, h1w), torch.empty(n, h2w), torch.empty(n, n_out)
    lib = library()
    runs = [(0, slots[0], n)] if slots == list(range(slots[0], slots[0] + n)) else [
        (k, s, 1) for k, s in enumerate(slots)
    ]  # fmt: skip
    for k, s, count in runs:  # k: the first row of x and out; s: its slot
        ptrs = [t.data_ptr() + t.stride(0) * t.element_size() * s for t in (w1, b1, w2, b2)]
        lib.pf_forward(
            count, 1, n_in, h1w, h2w, n_out, _p(x[k]), *ptrs,
            w3t.data_ptr() + w3t.stride(0) * 4 * s, b3.data_ptr() + b3.stride(0) * 4 * s, True,
            _p(h1[k]), _p(h2[k]), _p(out[k]),
            _NO_WORK.ctypes.data,  # one row reads the hidden weights in place: no scratch
        )  # fmt: skip
    return list(out.double().numpy())


# -- one TD3 update of every member with a batch -----------------------------------------
def update(stack: StackedTD3, b: Batch, learn: list[int], due: list[int]) -> None:
    """The TD3 step of :meth:`rl.stacked.StackedTD3.update` for the portable precision:
    ``b`` the members' stacked batches, ``learn`` the slots that update, ``due`` those whose
    actor and targets move. Each C step runs member by member (``pf_targets``,
    ``pf_critic_grads``, ``pf_actor_grads``: a member's forward passes and their backward
    while its activations are in cache); Adam runs on every member at once."""
    cfg, nets, lib = stack.cfg, stack.nets, library()
    s, batch, n_obs, n_act = stack.slots, b.obs.shape[1], b.obs.shape[2], b.act.shape[2]
    h1w, h2w = nets["actor"].params[0].shape[-1], nets["actor"].params[2].shape[-1]
    sizes = (batch, n_obs, n_act, h1w, h2w)
    work = torch.empty(lib.pf_step_work(*sizes))
    obs, act = b.obs.contiguous(), b.act.contiguous()  # held: C reads them
    # the TD target, with each member's own smoothing noise
    noise = torch.zeros_like(act)
    for i in learn:
        std, clip = cfg.policy_noise, cfg.noise_clip
        if cfg.absolute_target_noise:
            std, clip = std / stack.agents[i].action_scale, clip / stack.agents[i].action_scale
        smoothing_noise((batch, n_act), std, clip, stack.generators[i], out=noise[i])
    y = torch.empty(s, batch, 1)
    rows = np.array(learn, dtype=np.int32)
    next_obs, reward, terminated = (t.contiguous() for t in (b.next_obs, b.reward, b.terminated))
    targets = (_Layers(nets["actor_target"]), _Layers(nets["critic_target"]))
    lib.pf_targets(
        len(learn), _p(rows), *sizes, _p(next_obs), _p(noise), _p(reward), _p(terminated),
        cfg.discount, int(cfg.bootstrap_terminal), targets[0].ptrs, targets[1].ptrs, _p(y),
        _p(work),
    )  # fmt: skip
    # the critics: d/dq of each head's mean squared error
    critic = _Layers(nets["critic"])
    grads = _Grads(nets["critic"])
    lib.pf_critic_grads(
        len(learn), _p(rows), *sizes, _p(obs), _p(act), _p(y), 2.0 / batch, critic.ptrs,
        grads.ptrs, _p(work),
    )  # fmt: skip
    _adam(stack, "critic", grads.laid_out(), learn, cfg.critic_lr, due)
    if not due:
        return
    # the actor, through the stepped critic's first head: d(-mean q1)/d(action)
    rows = np.array(due, dtype=np.int32)
    grads, actor, critic = _Grads(nets["actor"]), _Layers(nets["actor"]), _Layers(nets["critic"])
    lib.pf_actor_grads(
        len(due), _p(rows), *sizes, _p(obs), -1.0 / batch, actor.ptrs, critic.ptrs, grads.ptrs,
        _p(work),
    )  # fmt: skip
    _adam(stack, "actor", grads.laid_out(), due, cfg.actor_lr, due)


class _Layers:
    """A stacked network's six parameters as the C steps read them (the output layer's
    weight transposed, ``(out, in)``), and their pointers (valid while this is held: the
    transposed copy is its own)."""

    def __init__(self, net: _Net) -> None:
        w1, b1, w2, b2, w3, b3 = (t.detach() for t in net.params)
        self.held = (w1, b1, w2, b2, w3.transpose(-1, -2).contiguous(), b3)
        self.ptrs = (ctypes.c_void_p * 6)(*(_p(t) for t in self.held))


class _Grads:
    """Room for a stacked network's six gradients, laid out as the C steps write them."""

    def __init__(self, net: _Net) -> None:
        self.tensors = [torch.empty_like(t) for t in net.params]
        w3 = net.params[4]
        self.tensors[4] = torch.empty(*w3.shape[:-2], w3.shape[-1], w3.shape[-2])  # (out, in)
        self.ptrs = (ctypes.c_void_p * 6)(*(_p(t) for t in self.tensors))

    def laid_out(self) -> list[torch.Tensor]:
        """The gradients in the parameters' layout (the output layer's weight ``(in, out)``)."""
        out = list(self.tensors)
        out[4] = out[4].transpose(-1, -2).contiguous()
        return out


def _adam(
    stack: StackedTD3, name: str, grads: list[torch.Tensor], slots: list[int], lr: float,
    due: list[int],
) -> None:  # fmt: skip
    net: _Net = stack.nets[name]
    target = stack.nets[f"{name}_target"]
    assert net.exp_avg is not None and net.exp_avg_sq is not None and net.steps is not None
    beta1, beta2 = (0.9, 0.999)
    t = np.array([net.steps[i] + 1 for i in slots], dtype=np.float64)
    rows = np.array(slots, dtype=np.int32)
    step_size = (lr / (1.0 - beta1**t)).astype(np.float32)
    bc2_sqrt = np.sqrt(1.0 - beta2**t).astype(np.float32)
    lerp = np.array([i in due for i in slots], dtype=np.int32)
    lib, tau, shared = library(), stack.cfg.tau, (_p(rows), _p(step_size), _p(bc2_sqrt), _p(lerp))
    state = zip(net.params, grads, net.exp_avg, net.exp_avg_sq, target.params, strict=True)
    for p, g, m, v, tp in state:
        lib.pf_adam(
            len(slots), *shared, p.numel() // p.shape[0], p.data_ptr(), g.data_ptr(),
            m.data_ptr(), v.data_ptr(), beta1, beta2, 1e-8, tp.data_ptr(), tau,
        )  # fmt: skip
    for i in slots:
        net.steps[i] += 1
