"""The population's bfloat16 kernels (rl.fused): the MLP against float32 autograd, the
rounding against torch's, Adam against torch's Adam, and slots that never see each other."""

from dataclasses import replace

import pytest
import torch
from torch.optim.adam import adam as torch_adam

import rl.fused as fused
from rl.config import TD3Config
from rl.stacked import BETAS, EPS, StackedTD3, _Net
from rl.td3 import TD3, Batch

# (slots, batch, inputs, hidden, outputs): the paper's sizes, then shapes that leave
# tails everywhere (a partial block of units and of rows, more inputs than the
# registers hold, more than two outputs)
SHAPES = [(4, 256, 8, 256, 1), (3, 37, 6, 40, 2), (2, 5, 9, 16, 3), (2, 3, 1, 1, 1)]


def _mlp(s, batch, inputs, hidden, outputs, seed=0):
    g = torch.Generator().manual_seed(seed)

    def leaf(*shape, scale):
        return (torch.randn(*shape, generator=g) * scale).requires_grad_(True)

    x = leaf(s, batch, inputs, scale=1.0)
    layers = [
        (leaf(s, inputs, hidden, scale=0.3), leaf(s, 1, hidden, scale=0.1)),
        (leaf(s, hidden, hidden, scale=0.06), leaf(s, 1, hidden, scale=0.1)),
        (leaf(s, hidden, outputs, scale=0.06), leaf(s, 1, outputs, scale=0.1)),
    ]
    return x, layers


def _reference(x, layers):
    (w1, b1), (w2, b2), (w3, b3) = layers
    h = torch.relu(torch.baddbmm(b1, x, w1))
    h = torch.relu(torch.baddbmm(b2, h, w2))
    return torch.baddbmm(b3, h, w3)


def _rel(a, b):
    a, b = a.detach(), b.detach().float()
    return float((a - b).norm() / a.norm().clamp_min(1e-30))


def _inputs(x, layers, w16):
    (w1, b1), (_, b2), (w3, b3) = layers
    return [x, w1, b1, w16, b2, w3, b3]


def _emulated(x, layers, w16, g):
    """The fused MLP's own roundings, everything else in float64: its output and
    gradients (x, w1, b1, w2, b2, w3, b3)."""
    (w1, b1), (_, b2), (w3, b3) = [(w.detach(), b.detach()) for w, b in layers]
    d, bf = torch.float64, torch.bfloat16
    x, w1, b1, b2, w3, b3, g = (t.detach().to(d) for t in (x, w1, b1, b2, w3, b3, g))
    h1 = torch.relu(x @ w1 + b1).to(bf)
    z2 = torch.bmm(h1, w16.detach())  # the same bfloat16 matmul
    v = z2.to(d) + b2
    q = torch.relu(v) @ w3 + b3
    gz2 = ((g @ w3.transpose(1, 2)) * (v > 0)).to(bf)
    gh1 = torch.bmm(gz2, w16.detach().transpose(1, 2)).to(d)
    gz1 = gh1 * (h1 > 0)
    grads = (gz1 @ w1.transpose(1, 2), x.transpose(1, 2) @ gz1, gz1.sum(1, keepdim=True),
             torch.bmm(h1.transpose(1, 2), gz2).to(d), gz2.to(d).sum(1, keepdim=True),
             torch.relu(v).transpose(1, 2) @ g, g.sum(1, keepdim=True))  # fmt: skip
    return q, grads


@pytest.mark.parametrize("shape", SHAPES)
def test_the_fused_mlp_computes_its_own_roundings_exactly_as_documented(shape):
    x, layers = _mlp(*shape)
    w16 = layers[1][0].detach().bfloat16().requires_grad_(True)
    out = fused.mlp(layers, w16, x)
    assert out.dtype == torch.float32
    g = torch.randn_like(out)
    got = torch.autograd.grad(out, _inputs(x, layers, w16), g)
    assert got[3].dtype == torch.bfloat16  # the hidden weight's, for Adam to read
    q, want = _emulated(x, layers, w16, g)
    # float32 sums against float64 ones, and now and then a bfloat16 rounded the other
    # way at a tie's edge: 1e-3; a missing bias, a wrong mask or transpose is off by ~1
    assert _rel(q, out) < 1e-4
    for name, a, b in zip(("x", "w1", "b1", "w2", "b2", "w3", "b3"), want, got, strict=True):
        assert a.shape == b.shape, name
        assert _rel(a, b) < 1e-3, name


def test_the_fused_mlp_is_float32_autograd_to_bfloat16_accuracy():
    x, layers = _mlp(*SHAPES[0])  # the paper's sizes
    w16 = layers[1][0].detach().bfloat16().requires_grad_(True)
    ref = _reference(x, layers)
    out = fused.mlp(layers, w16, x)
    assert _rel(ref, out) < 0.01  # Q values: bfloat16 activations, float32 sums
    g = torch.randn_like(ref)
    (w1, b1), (w2, b2), (w3, b3) = layers
    want = torch.autograd.grad(ref, [x, w1, b1, w2, b2, w3, b3], g)
    got = torch.autograd.grad(out, _inputs(x, layers, w16), g)
    for name, a, b in zip(("x", "w1", "b1", "w2", "b2", "w3", "b3"), want, got, strict=True):
        assert _rel(a, b) < 0.06, name  # bfloat16 activations and gradients


def test_only_the_gradients_asked_for_are_computed():
    x, layers = _mlp(2, 16, 8, 32, 1)
    w16 = layers[1][0].detach().bfloat16()
    detached = [(w.detach(), b.detach()) for w, b in layers]
    gx = torch.autograd.grad(fused.mlp(detached, w16, x).sum(), x)[0]
    full = torch.autograd.grad(fused.mlp(layers, w16, x).sum(), x)[0]
    assert torch.equal(gx, full)


@pytest.mark.parametrize("shape", SHAPES[:3])
def test_a_slot_gives_the_same_bits_whatever_the_other_slots(shape):
    x, layers = _mlp(*shape)
    w16 = layers[1][0].detach().bfloat16().requires_grad_(True)
    out = fused.mlp(layers, w16, x)
    grads = torch.autograd.grad(out.square().sum(), _inputs(x, layers, w16))
    alone = [t[1:2].detach().requires_grad_(True) for t in _inputs(x, layers, w16)]
    xs, w1, b1, w16s, b2, w3, b3 = alone
    out_alone = fused.mlp([(w1, b1), (None, b2), (w3, b3)], w16s, xs)
    grads_alone = torch.autograd.grad(out_alone.square().sum(), alone)
    assert torch.equal(out_alone, out[1:2])
    for a, b in zip(grads, grads_alone, strict=True):
        assert torch.equal(a[1:2], b)


def test_bfloat16_rounding_is_torchs_to_the_bit():
    """The first layer with one input of 1 and weight 0 writes bf16(relu(bias)): every
    rounding case (ties both ways, carries into the exponent, huge, inf) in both the vector
    blocks and the scalar tail, against torch's cast."""
    g = torch.Generator().manual_seed(3)
    base = torch.randn(4096, generator=g) * torch.logspace(-30, 30, 4096)
    ulp_half = torch.tensor([1.0 + 2**-8, 1.0 + 3 * 2**-8, 1.0 + 2**-8 + 2**-20, 255.5 / 128])
    special = torch.tensor([float("inf"), 3.4e38, 1e-40, 0.0, -1.0, 65504.0])
    values = torch.cat([base, ulp_half, special])
    hidden = values.numel()  # 4106: blocks of 32 and a tail of 10
    x = torch.ones(1, 1, 1)
    w1, b1 = torch.zeros(1, 1, hidden), values.view(1, 1, hidden).contiguous()
    h1 = torch.empty(1, 1, hidden, dtype=torch.bfloat16)
    fused.library().l1_forward(1, 1, 1, hidden, x.data_ptr(), w1.data_ptr(), b1.data_ptr(),
                               h1.data_ptr())  # fmt: skip
    want = torch.relu(values).to(torch.bfloat16)
    assert torch.equal(h1.view(-1).view(torch.int16), want.view(torch.int16))


def _net(slots, seed):
    g = torch.Generator().manual_seed(seed)
    shapes = [(6, 32), (32,), (32, 32), (32,), (32, 1), (1,)]
    params = [torch.randn(slots, 2, *sh, generator=g) * 0.1 for sh in shapes]
    net = _Net(params, [torch.randn_like(p).abs() * 1e-3 for p in params],
               [torch.rand_like(p) * 1e-4 for p in params], [3, 0, 7][:slots])  # fmt: skip
    net.low = params[2].to(torch.bfloat16)
    for p in params:
        p.grad = torch.randn(p.shape, generator=g)
    net.low.grad = params[2].grad.to(torch.bfloat16)  # type: ignore[union-attr]
    return net


def test_fused_adam_is_torchs_adam_on_the_listed_slots_and_moves_their_targets():
    net, target = _net(3, 0), _net(3, 1)
    before = [p.clone() for p in net.params]
    target_before = [t.clone() for t in target.params]
    ref = [p.clone() for p in net.params]
    m, v = [t.clone() for t in net.exp_avg], [t.clone() for t in net.exp_avg_sq]
    grads = [p.grad.clone() for p in net.params]
    grads[2] = net.low.grad.float()  # what the kernel reads for the hidden weight
    slots, due, lr, tau = [0, 2], [2], 1e-3, 0.005
    for i in slots:  # torch's Adam, one slot's rows at a time, its own step count
        steps = [torch.tensor(float(net.steps[i])) for _ in ref]
        torch_adam([r[i] for r in ref], [g[i] for g in grads], [t[i] for t in m],
                   [t[i] for t in v], [], steps, fused=True, amsgrad=False, beta1=BETAS[0],
                   beta2=BETAS[1], lr=lr, weight_decay=0.0, eps=EPS, maximize=False)  # fmt: skip
    fused.adam(net, target, slots, due, lr, tau, BETAS, EPS)
    for j, (p, r, b) in enumerate(zip(net.params, ref, before, strict=True)):
        assert torch.equal(p[1], b[1]), j  # slot 1 was not listed: untouched
        assert torch.allclose(p, r, rtol=0, atol=1e-7), j
        assert torch.allclose(net.exp_avg[j], m[j], rtol=1e-6, atol=1e-12), j
        assert torch.allclose(net.exp_avg_sq[j], v[j], rtol=1e-6, atol=1e-14), j
    assert torch.equal(net.low, net.params[2].to(torch.bfloat16))  # the copy, to the bit
    for j, (t, b) in enumerate(zip(target.params, target_before, strict=True)):
        assert torch.equal(t[:2], b[:2]), j  # not due: the target stays
        assert torch.allclose(t[2], b[2] + tau * (net.params[j][2] - b[2]), atol=1e-8), j
    assert torch.equal(target.low[2], target.params[2][2].to(torch.bfloat16))


def test_no_compiler_stops_a_bfloat16_population_before_it_starts(monkeypatch):
    from safefilter.errors import CompilerNotFoundError

    def no_compiler(*args, **kwargs):
        raise CompilerNotFoundError("no C compiler found")

    fused.library.cache_clear()
    monkeypatch.setattr(fused, "build_library", no_compiler)
    try:
        agents = [TD3(6, 2, replace(TD3Config(), hidden=16), action_scale=0.005)]
        with pytest.raises(CompilerNotFoundError, match="--dtype float32"):
            StackedTD3(agents, [torch.Generator()], "bfloat16")
        StackedTD3(agents, [torch.Generator()], "float32")  # float32 needs none
    finally:
        fused.library.cache_clear()  # the next caller builds (finds) the real one


def test_each_kind_of_cpu_gets_its_own_library(monkeypatch, tmp_path):
    """-march=native: a cache shared by machines (a cluster's home) must not hand one
    CPU's build to another."""
    monkeypatch.setenv("SAFEFILTER_CACHE", str(tmp_path))
    fused.library.cache_clear()
    try:
        here = fused.library()._name
        monkeypatch.setattr(fused, "_cpu", lambda: "another-cpu")
        fused.library.cache_clear()
        there = fused.library()._name
        assert here != there and {p.suffix for p in tmp_path.iterdir()} >= {".so"}
    finally:
        fused.library.cache_clear()


def test_a_bfloat16_population_learns_what_float32_learns():
    """The whole bfloat16 update (C kernels, C Adam, bfloat16 copies, targets, the delayed
    actor step) moves the weights as the float32 one does, to bfloat16's accuracy."""

    def learners(dtype):
        agents, gens = [], []
        for seed in range(2):
            torch.manual_seed(seed)
            agents.append(TD3(6, 2, replace(TD3Config(), hidden=64), action_scale=0.005))
            gens.append(torch.Generator().manual_seed(seed))
        return agents, StackedTD3(agents, gens, dtype)

    (a32, s32), (a16, s16) = learners("float32"), learners("bfloat16")
    nets = ("actor", "critic", "actor_target", "critic_target")

    def flat(agent, net):
        return torch.cat([p.detach().flatten() for p in getattr(agent, net).parameters()])

    start = {(i, n): flat(a32[i], n) for i in range(2) for n in nets}
    g = torch.Generator().manual_seed(9)
    for _ in range(6):  # the actor and the targets move on updates 2, 4, 6
        b = Batch(torch.randn(64, 6, generator=g), torch.rand(64, 2, generator=g) * 2 - 1,
                  torch.randn(64, 1, generator=g), torch.randn(64, 6, generator=g),
                  (torch.rand(64, 1, generator=g) < 0.1).float())  # fmt: skip
        s32.update([b, b])
        s16.update([b, b])
    for (i, net), w0 in start.items():
        moved32, moved16 = flat(a32[i], net) - w0, flat(a16[i], net) - w0
        assert moved32.norm() > 0, net
        cos = float(moved32 @ moved16 / (moved32.norm() * moved16.norm()))
        assert cos > 0.99, (net, cos)  # measured 0.998 and up: the same steps
        assert _rel(moved32, moved16) < 0.1, net  # of the same length


@pytest.mark.parametrize("native", [True, False], ids=["onednn", "float32-matmul"])
def test_both_ways_of_the_hidden_matmul_round_its_float32_sums_once(monkeypatch, native):
    """oneDNN's bfloat16 bmm and the float32 way taken on CPUs without it: the exact
    result rounded to bfloat16, but where float32's sums sit on a rounding edge."""
    monkeypatch.setattr(fused, "native_bf16", lambda: native)
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, 37, 64, generator=g).bfloat16()
    b = torch.randn(3, 40, 64, generator=g).bfloat16().transpose(1, 2)  # as the backward's
    for x, y in ((a, b), (a.transpose(1, 2).contiguous().transpose(1, 2), b)):
        got = fused.bmm16(x, y)
        exact = torch.bmm(x.double(), y.double())
        assert got.dtype == torch.bfloat16 and got.shape == exact.shape
        assert (got == exact.to(torch.bfloat16)).float().mean() > 0.99
        ulp = 2.0 ** (torch.floor(torch.log2(exact.abs().clamp_min(1e-30))) - 7)
        assert bool(((got.double() - exact).abs() <= ulp).all())  # never off by more
