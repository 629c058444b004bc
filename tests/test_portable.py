"""The portable precision: its kernels compute the MLP's gradients and TD3's update, and
their bits do not depend on the instruction-set level they are built for."""

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from rl_helpers import TINY_TD3, all_weights, learner_batch, learners, tiny

from rl import portable
from rl.config import RunConfig, StopRule
from rl.population import run_population
from rl.runner import RunPaths
from rl.stacked import StackedTD3

HERE = Path(__file__).parent
ROOT = HERE.parent


def _params(slots, heads, sizes, seed):
    g = torch.Generator().manual_seed(seed)
    out = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:], strict=True):
        out.append(torch.randn(slots, heads, n_in, n_out, generator=g) / n_in**0.5)
        out.append(torch.randn(slots, heads, n_out, generator=g) * 0.1)
    return out


def _autograd(params, x, squash):
    """The same MLP by torch's autograd, in float64: the reference."""
    ps = [p.double().reshape(x.shape[0], *p.shape[2:]).requires_grad_(True) for p in params]
    xd = x.double().requires_grad_(True)
    h = xd
    for j in range(0, 6, 2):
        h = torch.baddbmm(ps[j + 1].unsqueeze(1), h, ps[j])
        if j < 4:
            h = torch.relu(h)
    return (torch.tanh(h) if squash else h), ps, xd


@pytest.mark.parametrize("squash", [False, True])
@pytest.mark.parametrize("sizes", [(8, 256, 256, 1), (6, 37, 21, 2)])  # odd sizes: the tails
def test_forward_and_backward_are_the_mlps(squash, sizes):
    slots, heads, batch = 3, 2, 29
    params = _params(slots, heads, sizes, seed=1)
    x = torch.randn(slots * heads, batch, sizes[0], generator=torch.Generator().manual_seed(2))
    g_out = torch.randn(slots * heads, batch, sizes[-1], generator=torch.Generator().manual_seed(3))
    cache = portable.forward(params, x, squash)
    grads, gx = portable.backward(cache, g_out, params=True, inputs=True)
    ref, ps, xd = _autograd(params, x, squash)
    (ref * g_out.double()).sum().backward()
    np.testing.assert_allclose(cache.out, ref.detach(), rtol=1e-5, atol=1e-6)
    for got, want in zip([*grads, gx], [*[p.grad for p in ps], xd.grad], strict=True):
        np.testing.assert_allclose(got.reshape(want.shape), want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("sizes", [(8, 256, 256, 1), (6, 37, 21, 2)])
def test_a_forward_that_drops_its_activations_has_the_same_output(sizes):
    slots, heads, batch = 3, 2, 101  # not a multiple of the rows a chunk takes
    params = _params(slots, heads, sizes, seed=4)
    x = torch.randn(slots * heads, batch, sizes[0], generator=torch.Generator().manual_seed(5))
    for squash in (False, True):
        kept = portable.forward(params, x, squash)
        dropped = portable.forward(params, x, squash, keep=False)
        assert torch.equal(kept.out, dropped.out)
        assert kept.h1.shape == (slots * heads, batch, sizes[1]) and dropped.h1.numel() == 0


def test_acting_follows_the_members_weights_and_a_copys_changes():
    """A member acts with what the stack has learned so far, exactly as the stack's own
    forward computes it for that row; a copy's weights changed in place are noticed."""
    agents, gens = _agents(2)
    stack = StackedTD3(agents, gens, "portable")
    agents[0].portable = True  # as a portable member's Trainer sets it
    obs = learner_batch(0, 7).obs[:1]

    def own_forward():
        params = [t[:1] for t in stack.nets["actor"].params]
        return portable.forward(params, obs.unsqueeze(0), squash=True).out[0, 0].double()

    before = agents[0].act(obs[0].numpy().astype("float64"))
    assert torch.equal(torch.from_numpy(before), own_forward())
    for k in range(2):
        stack.update([learner_batch(0, k), learner_batch(1, k)])
    after = agents[0].act(obs[0].numpy().astype("float64"))
    assert torch.equal(torch.from_numpy(after), own_forward()) and not np.array_equal(after, before)
    copy = torch.nn.Sequential(*(torch.nn.Linear(a, b) for a, b in ((6, 32), (32, 32), (32, 2))))
    copy.insert(1, torch.nn.ReLU())
    copy.insert(3, torch.nn.ReLU())
    for _ in range(2):  # the second time, a weight its layout copied has changed in place
        with torch.no_grad():
            want = torch.tanh(copy(obs[0])).double().numpy()
            np.testing.assert_allclose(portable.act(copy, obs[0].numpy()), want, rtol=1e-5)
            copy[0].weight.mul_(-1.0)


def test_a_relu_at_zero_passes_no_gradient():
    params = _params(1, 1, (2, 16, 16, 1), seed=0)
    params[1].fill_(-10.0)  # every first-layer unit off
    cache = portable.forward(params, torch.rand(1, 4, 2), squash=False)
    grads, gx = portable.backward(cache, torch.ones(1, 4, 1), inputs=True)
    assert torch.all(cache.h1 == 0)
    assert torch.all(grads[0] == 0) and torch.all(grads[2] == 0) and torch.all(gx == 0)


def test_tanh_and_the_normal_draws_are_close_to_the_librarys():
    one, zero = torch.ones(1, 1, 1, 1), torch.zeros(1, 1, 1)
    layers = [one, zero + 12, one, zero, one, zero - 12]  # the output: x, rounded twice
    x = torch.linspace(-12, 12, 4001).view(1, -1, 1)
    pre = portable.forward(layers, x, squash=False).out.double()
    out = portable.forward(layers, x, squash=True).out
    np.testing.assert_allclose(out, torch.tanh(pre), atol=1.2e-7, rtol=0)  # within an ulp
    draws = portable.standard_normal((200_000,), torch.Generator().manual_seed(0)).double()
    assert abs(draws.mean()) < 0.01 and abs(draws.std() - 1) < 0.01
    assert abs((draws.abs() < 1).double().mean() - 0.6827) < 0.005  # the normal's mass
    again = portable.standard_normal((200_000,), torch.Generator().manual_seed(0)).double()
    assert torch.equal(draws, again)
    noise = portable.smoothing_noise((1000,), 0.2, 0.5, torch.Generator().manual_seed(1))
    assert noise.abs().max() == 0.5 and (noise.abs() == 0.5).sum() > 0


def test_a_population_acts_for_every_member_as_each_would_alone():
    agents, gens = _agents(3)
    stack = StackedTD3(agents, gens, "portable")
    for a in agents:
        a.portable = True
    for k in range(2):
        stack.update([learner_batch(i, k) for i in range(3)])
    obs = [learner_batch(i, 5).obs[0].numpy().astype("float64") for i in range(3)]
    alone = [a.act(o) for a, o in zip(agents, obs, strict=True)]
    for slots in ([0, 1, 2], [1, 2], [0, 2], [2]):  # the first slots in one call, or not
        together = stack.act(slots, [obs[i] for i in slots])
        assert sorted(together) == slots
        assert all(np.array_equal(together[i], alone[i]) for i in slots)
    assert StackedTD3(*_agents(2), "float32").act([0, 1], obs[:2]) == {}  # each acts alone


def test_eight_at_a_time_is_one_at_a_time():
    """tanh and the normal draws run eight lanes at once where they can and one at a time
    for the rest: the same bits either way (else a number would depend on its position)."""
    x = torch.cat([torch.linspace(-12, 12, 40_000), torch.randn(16_000) * 3]).view(1, -1, 1)
    layers = [torch.ones(1, 1, 1, 1), torch.zeros(1, 1, 1) + 20]
    layers += [torch.ones(1, 1, 1, 1), torch.zeros(1, 1, 1), torch.ones(1, 1, 1, 1)]
    layers.append(torch.zeros(1, 1, 1) - 20)  # the output: x (rounded twice), then tanh
    eights = portable.forward(layers, x, squash=True).out.flatten()
    slots = x.numel() // 7  # seven rows a slot: every one takes the one-at-a-time tail
    singles = portable.forward(
        [t.expand(slots, *t.shape[1:]) for t in layers], x.view(slots, 7, 1), squash=True
    ).out.flatten()  # fmt: skip
    assert torch.equal(eights, singles)
    n = 4_000
    bits = torch.randint(
        0, 1 << 24, (2 * n,), generator=torch.Generator().manual_seed(6), dtype=torch.int32
    )
    lib, all_at_once, one = portable.library(), torch.empty(n), torch.empty(n)
    lib.pf_normal(n, bits.data_ptr(), all_at_once.data_ptr())
    for k in range(n):
        lib.pf_normal(1, bits.data_ptr() + 8 * k, one.data_ptr() + 4 * k)
    assert torch.equal(all_at_once, one)
    noise, noise_one = torch.empty(n), torch.empty(n)
    lib.pf_normal_noise(n, bits.data_ptr(), 0.2, 0.5, noise.data_ptr())
    for k in range(n):
        lib.pf_normal_noise(1, bits.data_ptr() + 8 * k, 0.2, 0.5, noise_one.data_ptr() + 4 * k)
    assert torch.equal(noise, noise_one)


def _agents(n, hidden=32, **td3):
    return learners(n, replace(TINY_TD3, hidden=hidden, **td3))


def test_the_update_is_td3s():
    """Without target noise (the one draw the two precisions make differently), a portable
    update moves the weights as torch's float32 update does, up to float32 rounding."""
    (a32, g32), (ap, gp) = _agents(2, policy_noise=0.0), _agents(2, policy_noise=0.0)
    f32, port = StackedTD3(a32, g32, "float32"), StackedTD3(ap, gp, "portable")
    for k in range(2):  # the second update is due: the actor and the targets move too
        f32.update([learner_batch(0, k), learner_batch(1, k)])
        port.update([learner_batch(0, k), learner_batch(1, k)])
        for x, y in zip(a32, ap, strict=True):
            before = all_weights(x)
            np.testing.assert_allclose(all_weights(y), before, rtol=0, atol=2e-6)
    moved = all_weights(ap[0]) - all_weights(_agents(1, policy_noise=0.0)[0][0])
    assert moved.abs().max() > 1e-4  # it learned


_LEVEL_SCRIPT = """
import hashlib, sys, torch
sys.path.insert(0, {tests!r})
from rl_helpers import TINY_TD3, all_weights, learner_batch, learners
from dataclasses import replace
from rl import portable
from rl.stacked import StackedTD3
agents, gens = learners(2, replace(TINY_TD3, hidden=40))
stack = StackedTD3(agents, gens, "portable")
for k in range(3):
    stack.update([learner_batch(0, k, 24), learner_batch(1, k, 24)])
act = agents[0].act(learner_batch(0, 9).obs[0].numpy().astype("float64"))
blob = b"".join(all_weights(a).numpy().tobytes() for a in agents) + act.tobytes()
print(portable.level(), hashlib.sha256(blob).hexdigest())
"""


def _levels():
    """The -march levels this CPU runs: x86-64-v2 (no FMA), v3 (AVX2, FMA), native."""
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    if "x86_64" not in os.uname().machine or " fma " not in flags:
        pytest.skip("the instruction-set levels are x86-64's, and v3 needs FMA")
    return ["x86-64-v2", "x86-64-v3", "native"]


def _at(level, script, *args, timeout=600):
    env = {**os.environ, "PORTABLE_MARCH": level, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", script, *args], env=env, capture_output=True, text=True,
        timeout=timeout, check=True, cwd=ROOT,
    ).stdout.split()  # fmt: skip


@pytest.mark.slow
def test_updates_have_the_same_bits_at_every_instruction_set_level():
    got = {level: _at(level, _LEVEL_SCRIPT.format(tests=str(HERE))) for level in _levels()}
    assert got["x86-64-v2"][0] == "fmaf" and got["x86-64-v3"][0] == "avx2+fma"
    assert len({h for _, h in got.values()}) == 1, got


_RUN_SCRIPT = """
import json, sys
sys.path.insert(0, {tests!r})
from dataclasses import replace
from pathlib import Path
from rl_helpers import tiny
from rl.config import StopRule
from rl.population import run_population
from rl.runner import RunPaths
out = Path(sys.argv[1])
cfgs = [replace(tiny(v, seed=s), trainer="population", dtype="portable")
        for s, v in enumerate(("SSA+RL", "PSN+SSA+RL", "LfD+SSA+RL"))]
paths = [RunPaths.of(c, out, out / "ck") for c in cfgs]
done, failed = run_population(cfgs, StopRule(min_episodes=3), paths, checkpoint_seconds=0)
assert not failed, failed
recs = [[{{k: v for k, v in r.items() if k != "wall_time"}} for r in done[i]] for i in range(3)]
print(json.dumps(recs, sort_keys=True).replace(" ", ""))
"""


@pytest.mark.slow
def test_records_are_the_same_at_every_instruction_set_level(tmp_path):
    runs = {
        level: _at(level, _RUN_SCRIPT.format(tests=str(HERE)), str(tmp_path / level))[0]
        for level in _levels()
    }
    assert len(set(runs.values())) == 1
    records = json.loads(runs["native"])
    assert all(len(r) == 3 for r in records) and records[0] != records[1]


def test_rnd_is_refused_with_the_portable_precision():
    with pytest.raises(ValueError, match="RND predictor .* use dtype 'float32'"):
        RunConfig(variant="RND+SSA+RL", trainer="population", dtype="portable")


def test_a_portable_member_resumes_exactly(tmp_path):
    cfgs = [replace(tiny(v, seed=s), trainer="population", dtype="portable")
            for s, v in enumerate(("SSA+RL", "PSN+RL"))]  # fmt: skip

    def train(out, n):
        paths = [RunPaths.of(c, out, out / "ck") for c in cfgs]
        done, failed = run_population(cfgs, StopRule(min_episodes=n), paths, checkpoint_seconds=0)
        assert not failed
        return [[{k: v for k, v in r.items() if k != "wall_time"} for r in done[i]] for i in (0, 1)]

    ref = train(tmp_path / "ref", 4)
    train(tmp_path / "b", 2)
    assert train(tmp_path / "b", 4) == ref


def test_the_avx512_kernels_compile(tmp_path):
    """The AVX-512 branch of the kernels (16-lane vectors) is built here even where the
    CPU cannot run it: it must compile, warning-free, at x86-64-v4."""
    import shutil

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None or "x86_64" not in os.uname().machine:
        pytest.skip("needs a C compiler for x86-64")
    source = ROOT / "rl" / "csrc" / "portable.c"
    flags = [f for f in portable.FLAGS if f != "-shared"]
    for level in ("x86-64-v2", "x86-64-v3", "x86-64-v4"):
        out = tmp_path / f"{level}.o"
        command = [cc, f"-march={level}", *flags, "-Wall", "-Werror", "-c", str(source)]
        proc = subprocess.run([*command, "-o", str(out)], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        symbols = subprocess.run(["nm", str(out)], capture_output=True, text=True).stdout
        assert "pf_forward" in symbols and "pf_backward" in symbols
