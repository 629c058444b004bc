"""The population's bfloat16 MLP and Adam with their glue in C: four passes over the
activations where autograd made about a dozen, and no weight cast per update.

A stacked two-hidden-layer ReLU MLP (``S`` independent slots) is one
:class:`torch.autograd.Function` (:func:`mlp`): the first layer (a few inputs, float32
weights) and the output layer with the ReLU before it run in C (``csrc/stacked.c``),
forward and backward, and only the hidden 256x256 layer is a torch matmul in bfloat16
(oneDNN's: AMX or AVX-512 on CPUs that have them; :func:`bmm16` on CPUs without). What
autograd did in separate passes over the ``(S, B, 256)`` activations (a bias copy per
layer, each ReLU, its mask in the backward, the cast of the last activation to float32, a
slow matrix-vector product, an outer product, the bias gradients' sums) is done inside the
C loops, and the second layer's ReLU output is never stored. :func:`adam` is Adam and the
target update in one C pass per parameter, which also writes the bfloat16 copy of the
hidden weight that the next forward uses.

Precision: the first layer's products and sums are float32 and its output is rounded
once to bfloat16; the hidden layer is bfloat16 in, float32 accumulation (oneDNN, or
:func:`bmm16`), bfloat16 out, and its bias is added in float32 by the output layer's
kernel, which multiplies and sums in float32, so Q values keep float32's resolution. The
gradients are float32 except the hidden layer's activations' and weight's (bfloat16
matmuls, as autograd's were; Adam reads the weight's as it is). Every sum runs in an order
fixed by the slot's own data, so a slot's numbers do not depend on the other slots
(``tests/test_fused.py``).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import platform
from collections.abc import Mapping, Sequence
from importlib import resources
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from safefilter.cache import build_library, fingerprint, open_library
from safefilter.errors import CompilerNotFoundError

if TYPE_CHECKING:
    from .stacked import _Net

CFLAGS = (
    "-O3", "-march=native", "-mprefer-vector-width=512", "-ffp-contract=fast", "-fno-math-errno",
    "-shared", "-fPIC", "-std=c99",
)  # fmt: skip
"""-march=native: the vector width of the machine the library is built (and cached) on;
-ffp-contract=fast: fused multiply-adds (the numbers are this build's on this machine, as
the matmuls' are oneDNN's for this CPU); -fno-math-errno lets sqrtf vectorise (it changes
no result: it is never given < 0)."""

_P = ctypes.c_void_p
_I = ctypes.c_int
_F = ctypes.c_float
# adam_rows: n, slots, step sizes, bias corrections, lerp flags, row length; p, g32, g16,
# m, v; beta1, beta2, eps, 1 - beta1, 1 - beta2; p16, target, target16; tau
_ADAM = [_I, _P, _P, _P, _P, ctypes.c_int64, *[_P] * 5, *[_F] * 5, *[_P] * 3, _F]
_SIGNATURES = {
    "l1_forward": [_I, _I, _I, _I, _P, _P, _P, _P],
    "l1_backward": [_I, _I, _I, _I, _P, _P, _P, _P, _P, _P, _P],
    "out_forward": [_I, _I, _I, _I, _P, _P, _P, _P, _P],
    "out_backward": [_I, _I, _I, _I, _P, _P, _P, _P, _P, _P, _P],
    "adam_rows": _ADAM,
}


def _cpu() -> str:
    """What -march=native builds for: the CPU's model and feature flags (Linux), so that a
    compile cache shared between machines (a cluster's home directory) keeps one library
    per kind of CPU instead of loading one built for another."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags"))][:2]
    except OSError:
        lines = []
    ident = "".join(lines) or f"{platform.machine()} {platform.processor()}"
    return hashlib.sha256(ident.encode()).hexdigest()[:16]


@functools.cache
def native_bf16() -> bool:
    """Whether torch multiplies bfloat16 matrices with oneDNN on this CPU (x86 with AVX-512
    or AMX, ARM with BF16; ``torch.ops.mkldnn._is_mkldnn_bf16_supported``). Where it does
    not (x86 with AVX2 only), torch's own bfloat16 bmm is some 40x slower than float32's
    (``benchmarks/stacked_mlp.py`` prints both), so :func:`bmm16` takes another way there.
    Decided by the CPU's features, never by a timing, so that a machine always takes the
    same way."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # no such op in this torch: read the flags
        try:
            with open("/proc/cpuinfo") as f:
                flags = next((ln.split() for ln in f if ln.startswith("flags")), [])
        except OSError:
            return True
        return bool({"avx512bw", "avx512_bf16", "amx_bf16"} & set(flags))


def default_dtype(variant: str = "") -> str:
    """The population's precision for this CPU: bfloat16 where torch multiplies bfloat16
    matrices natively (:func:`native_bf16`: about 3x float32's speed there), elsewhere
    the portable float32 (:mod:`rl.portable`: faster than torch's float32 on a CPU with
    AVX2 only, and its records reproduce on any x86-64 CPU), or torch's float32 for a
    variant the portable kernels do not cover (RND's predictor). Read from the CPU's
    features, so a machine always makes the same choice; every record's header says which
    was taken."""
    if native_bf16():
        return "bfloat16"
    return "float32" if "rnd" in variant.lower() else "portable"


def bmm16(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``torch.bmm`` of two bfloat16 stacks, bfloat16 out. oneDNN multiplies in float32
    (a product of two bfloat16 numbers is exact in float32), sums in float32 and rounds the
    result to bfloat16 (to nearest even); without it (:func:`native_bf16`) the same numbers
    go through float32's matmul and are rounded alike: the same arithmetic but for the
    order of the sums (as between any two matmul kernels), at float32's speed."""
    if native_bf16():
        return torch.bmm(a, b)
    return torch.bmm(a.float(), b.float()).to(torch.bfloat16)


def build_kernels(
    source: str, tag: str, key: dict[str, object], flags: tuple[str, ...],
    signatures: Mapping[str, Sequence[Any]], what: str,
) -> ctypes.CDLL:  # fmt: skip
    """Build (or find in the compile cache) and load ``rl/csrc/<source>``, fingerprinted
    by ``tag`` and ``key`` (what its bits depend on), each function of ``signatures``
    typed; ``what`` names the precision that needs it, in the error a missing compiler
    gives."""
    body = resources.files("rl").joinpath(f"csrc/{source}").read_text()
    fp = fingerprint(tag, key, body)
    symbol = f"{source.removesuffix('.c')}_fingerprint"
    src = f'{body}\nconst char *{symbol}(void) {{ return "{fp}"; }}\n'
    try:
        path, _ = build_library(src, flags=flags)
    except CompilerNotFoundError as exc:
        raise CompilerNotFoundError(
            f"a {what} population runs its kernels in C (rl/csrc/{source}) and no C "
            "compiler was found (looked for $CC, cc, gcc and clang on PATH): install one "
            "(e.g. `apt-get install gcc`) or set CC, or train in float32 (--dtype float32)."
        ) from exc
    lib = open_library(path, symbol, fp)
    for name, args in signatures.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, None
    return lib


@functools.cache
def library() -> ctypes.CDLL:
    """The compiled kernels (built once per kind of CPU into the compile cache)."""
    return build_kernels(
        "stacked.c", "rl-stacked/1", {"cpu": _cpu()}, CFLAGS, _SIGNATURES, "bfloat16"
    )


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


class _MLP(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        x: torch.Tensor,
        w1: torch.Tensor,
        b1: torch.Tensor,
        w2_16: torch.Tensor,
        b2: torch.Tensor,
        w3: torch.Tensor,
        b3: torch.Tensor,
    ) -> torch.Tensor:
        lib = library()
        s, batch, inputs = x.shape
        hidden, outputs = w1.shape[2], w3.shape[2]
        x, w1, b1 = x.float().contiguous(), w1.contiguous(), b1.contiguous()
        h1 = torch.empty(s, batch, hidden, dtype=torch.bfloat16)
        lib.l1_forward(s, batch, inputs, hidden, _ptr(x), _ptr(w1), _ptr(b1), _ptr(h1))
        z2 = bmm16(h1, w2_16)  # its bias is added in C, in float32
        b2, w3t, b3 = b2.contiguous(), w3.transpose(1, 2).contiguous(), b3.contiguous()
        q = torch.empty(s, batch, outputs)
        lib.out_forward(s, batch, hidden, outputs, _ptr(z2), _ptr(b2), _ptr(w3t), _ptr(b3), _ptr(q))
        ctx.save_for_backward(x, w1, h1, w2_16, z2, b2, w3t)
        return q

    @staticmethod
    def backward(ctx: Any, gq: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        lib = library()
        x, w1, h1, w2_16, z2, b2, w3t = ctx.saved_tensors
        need_x, *need_params = ctx.needs_input_grad[:7]
        params = any(need_params)
        s, batch, inputs = x.shape
        hidden, outputs = w1.shape[2], w3t.shape[1]
        gq = gq.float().contiguous()
        gz2 = torch.empty_like(z2)
        gw3t = torch.empty_like(w3t) if params else None
        gb2 = torch.empty(s, 1, hidden) if params else None
        lib.out_backward(
            s, batch, hidden, outputs, _ptr(z2), _ptr(b2), _ptr(w3t), _ptr(gq), _ptr(gz2),
            _ptr(gw3t), _ptr(gb2),
        )  # fmt: skip
        gh1 = bmm16(gz2, w2_16.transpose(1, 2))
        gw1 = torch.empty_like(w1) if params else None
        gb1 = torch.empty(s, 1, hidden) if params else None
        gx = torch.empty_like(x) if need_x else None
        lib.l1_backward(
            s, batch, inputs, hidden, _ptr(x), _ptr(w1), _ptr(h1), _ptr(gh1), _ptr(gw1),
            _ptr(gb1), _ptr(gx),
        )  # fmt: skip
        if not params:
            return gx, None, None, None, None, None, None
        gw2 = bmm16(h1.transpose(1, 2), gz2)  # bfloat16: Adam reads it as it is
        gb3 = gq.sum(dim=1, keepdim=True)
        assert gw3t is not None
        return gx, gw1, gb1, gw2, gb2, gw3t.transpose(1, 2), gb3


def mlp(
    layers: list[tuple[torch.Tensor, torch.Tensor]], w2_16: torch.Tensor, x: torch.Tensor
) -> torch.Tensor:
    """The stacked MLP of ``layers`` ((weight (S, in, out), bias (S, 1, out)) per layer,
    float32) on ``x`` (S, B, in), its hidden layer's matmul with ``w2_16``, that layer's
    weight in bfloat16 (and the gradient goes to it, in bfloat16, not to ``layers``')."""
    (w1, b1), (_, b2), (w3, b3) = layers
    return _MLP.apply(x, w1, b1, w2_16.contiguous(), b2, w3, b3)  # one head: one copy


def adam(
    net: _Net,
    target: _Net,
    slots: list[int],
    due: list[int],
    lr: float,
    tau: float,
    betas: tuple[float, float],
    eps: float,
) -> None:
    """Adam (torch's, per slot: its own step count, bias corrections and moments) on the
    rows of ``slots`` of every parameter of ``net``, from their gradients (the hidden
    layer's from its bfloat16 copy), writing that copy anew; then the rows of ``due`` move
    their ``target`` (``target += tau * (online - target)``) and its bfloat16 copy. One C
    pass over each parameter's rows. Counts no step: the caller does."""
    assert net.exp_avg is not None and net.exp_avg_sq is not None and net.steps is not None
    lib, (beta1, beta2) = library(), betas
    t = np.array([net.steps[i] + 1 for i in slots], dtype=np.float64)
    rows = np.array(slots, dtype=np.int32)
    step_size = (lr / (1.0 - beta1**t)).astype(np.float32)
    bc2_sqrt = np.sqrt(1.0 - beta2**t).astype(np.float32)
    lerp = np.array([i in due for i in slots], dtype=np.int32)
    low_j = 2  # the hidden layer's weight
    for j, p in enumerate(net.params):
        row_len = p[0].numel()
        g = net.low.grad if j == low_j and net.low is not None else p.grad
        if g is None:
            raise RuntimeError(f"parameter {j} of a stepped network has no gradient")
        g32, g16 = (g, None) if g.dtype == torch.float32 else (None, g)
        p16 = net.low if j == low_j else None
        t16 = target.low if j == low_j else None
        lib.adam_rows(
            len(slots), rows.ctypes.data, step_size.ctypes.data, bc2_sqrt.ctypes.data,
            lerp.ctypes.data, row_len, _ptr(p.data), _ptr(g32), _ptr(g16),
            _ptr(net.exp_avg[j]), _ptr(net.exp_avg_sq[j]), beta1, beta2, eps, 1.0 - beta1,
            1.0 - beta2,
            _ptr(None if p16 is None else p16.data), _ptr(target.params[j].data),
            _ptr(t16), tau,
        )  # fmt: skip
