"""window_attention, triton backend: forward and all gradients against the float64 references.

Runs on CPU under the Triton interpreter (TRITON_INTERPRET=1, set by conftest.py without a
GPU) and, marked ``gpu``, on CUDA with half-precision tolerances. Every buffer the backend
writes is NaN-filled before the launch, so an element a kernel forgets to write fails.
"""
import warnings

import pytest
import torch

import aau_kernels as ak
from aau_kernels import dispatch
from aau_kernels.window_attention import reference

from .naive import naive_window_attention

wt = pytest.importorskip("aau_kernels.window_attention.triton")

INTERPRETED = pytest.mark.skipif(not wt.INTERPRET, reason="CPU tensors need TRITON_INTERPRET=1")
DEVICES = [pytest.param("cpu", marks=INTERPRETED), pytest.param("cuda", marks=pytest.mark.gpu)]
# Largest error allowed, relative to max(1, max |expected|): fp32 computes in fp32 (the GPU
# uses IEEE dots for fp32), fp16/bf16 round P and dS to the input dtype before the matmuls.
TOLERANCE = {torch.float32: 1e-4, torch.float16: 1e-2, torch.bfloat16: 4e-2}


@pytest.fixture(autouse=True)
def poisoned_outputs(monkeypatch):
    def nan_empty(shape, dtype, device):
        return torch.full(shape, float("nan"), dtype=dtype, device=device)

    monkeypatch.setattr(wt, "_empty", nan_empty)


def assert_close(actual, expected, dtype, name):
    actual, expected = actual.double().cpu(), expected.double().cpu()
    assert torch.isfinite(actual).all(), f"{name}: non-finite values"
    scale = max(1.0, expected.abs().max().item())
    err = (actual - expected).abs().max().item()
    assert err <= TOLERANCE[dtype] * scale, f"{name}: max error {err:.3g} > {TOLERANCE[dtype]} * {scale:.3g}"


def random_inputs(rng, b, h, w, heads, d, m, dtype, device, table_dtype=torch.float32):
    q, k, v = (torch.randn(b, h, w, heads, d, generator=rng).to(dtype) for _ in range(3))
    table = torch.randn((2 * m - 1) ** 2, heads, generator=rng).to(table_dtype)
    return [t.to(device) for t in (q, k, v, table)]


def check_against_reference(q, k, v, table, grad, window, shift, scale=None, op=ak.window_attention):
    """Forward and the four gradients of the triton backend (through ``op``) vs the float64
    reference."""
    ours = [t.detach().clone().requires_grad_() for t in (q, k, v, table)]
    out = op(*ours, window=window, shift=shift, scale=scale, backend="triton")
    assert out.dtype == q.dtype and out.shape == q.shape
    out.backward(grad)

    ref = [t.detach().double().requires_grad_() for t in (q, k, v, table)]
    ref_out = reference.window_attention(*ref, window=window, shift=shift, scale=scale or q.shape[-1] ** -0.5)
    ref_out.backward(grad.double())

    assert_close(out, ref_out, q.dtype, "out")
    for name, a, r in zip(("dq", "dk", "dv", "dtable"), ours, ref):
        assert a.grad.dtype == a.dtype, name
        assert_close(a.grad, r.grad, q.dtype, name)
    return out


CASES = [  # b, h, w, heads, d, window
    (2, 9, 10, 2, 16, 7),  # batch > 1, H and W not multiples of M, several heads
    (1, 5, 12, 3, 32, 7),  # H smaller than M
    (1, 6, 5, 1, 64, 7),  # H and W smaller than M: one window, the shift is dropped
    (1, 10, 11, 2, 16, 4),  # another window size (tile of 16 slots)
    (1, 12, 9, 2, 8, 8),  # the largest window (64 tokens fill the tile), d below 16
    (1, 7, 8, 2, 24, 3),  # d not a power of two
]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("shifted", [False, True])
@pytest.mark.parametrize("case", CASES, ids=lambda c: "x".join(map(str, c)))
def test_matches_reference(rng, device, case, shifted):
    b, h, w, heads, d, m = case
    q, k, v, table = random_inputs(rng, b, h, w, heads, d, m, torch.float32, device)
    shift = m // 2 if shifted else 0
    grad = torch.randn(q.shape, generator=rng).to(device)
    out = check_against_reference(q, k, v, table, grad, m, shift)
    naive = naive_window_attention(*(t.double().cpu() for t in (q, k, v, table)), m, shift, d**-0.5)
    assert_close(out, naive, torch.float32, "out vs naive loop")


@pytest.mark.parametrize("device", DEVICES)
def test_packed_qkv_views_and_strided_table_and_grad(rng, device):
    """q, k, v as unbind(3) views of one packed projection, a transposed table, a strided dO."""
    b, h, w, heads, d, m = 2, 8, 9, 2, 16, 7
    qkv = torch.randn(b, h, w, 3, heads, d, generator=rng).to(device)
    q, k, v = qkv.unbind(3)
    assert not q.is_contiguous()
    table = torch.randn(heads, (2 * m - 1) ** 2, generator=rng).to(device).t()  # strides (1, 169)
    grad = torch.randn(b, w, h, heads, d, generator=rng).to(device).transpose(1, 2)
    check_against_reference(q, k, v, table, grad, m, 3, scale=0.3)

    # Gradients reach the packed tensor itself.
    packed = qkv.clone().requires_grad_()
    ak.window_attention(*packed.unbind(3), table, window=m, shift=3, backend="triton").backward(grad)
    ref = qkv.double().requires_grad_()
    reference.window_attention(*ref.unbind(3), table.double(), window=m, shift=3, scale=d**-0.5).backward(grad.double())
    assert_close(packed.grad, ref.grad, torch.float32, "dqkv")


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("table_dtype", ["float32", "same"])
def test_half_precision(rng, device, dtype, table_dtype):
    """Autocast gives half q, k, v with a float32 table; a half model gives a half table."""
    b, h, w, heads, d, m = 1, 9, 10, 2, 16, 7
    q, k, v, table = random_inputs(rng, b, h, w, heads, d, m, dtype, device,
                                   torch.float32 if table_dtype == "float32" else dtype)
    grad = torch.randn(q.shape, generator=rng).to(dtype).to(device)
    check_against_reference(q, k, v, table, grad, m, 3)


@pytest.mark.parametrize("device, shape, dtype", [
    pytest.param("cpu", (2, 14, 13, 2), torch.float32, marks=INTERPRETED),
    pytest.param("cuda", (2, 14, 13, 2), torch.float32, marks=pytest.mark.gpu),
    pytest.param("cuda", (2, 272, 480, 3), torch.bfloat16, marks=pytest.mark.gpu),  # ~1000 partials
])
def test_table_gradient_is_deterministic(rng, device, shape, dtype):
    q, k, v, table = random_inputs(rng, *shape, 16, 7, dtype, device)
    table.requires_grad_(True)
    grad = torch.randn(q.shape, generator=rng).to(dtype).to(device)
    grads = []
    for _ in range(2):
        table.grad = None
        ak.window_attention(q, k, v, table, window=7, shift=3, backend="triton").backward(grad)
        grads.append(table.grad.clone())
    assert torch.equal(grads[0], grads[1])


@pytest.mark.parametrize("device", DEVICES)
def test_backward_op_takes_a_gradient_of_another_dtype(rng, device):
    """A direct call of the backward op with a float32 gradient for bfloat16 inputs (autograd
    always passes the output's dtype) gives what the bfloat16 gradient gives."""
    q, k, v, table = random_inputs(rng, 1, 9, 10, 2, 16, 7, torch.bfloat16, device)
    grad = torch.randn(q.shape, generator=rng).to(device)
    mixed = wt.window_attention_bwd_op(grad, q, k, v, table, 7, 3, 0.25)
    same = wt.window_attention_bwd_op(grad.to(q.dtype), q, k, v, table, 7, 3, 0.25)
    for name, a, b in zip(("dq", "dk", "dv", "dtable"), mixed, same):
        assert torch.equal(a, b), name


@pytest.mark.parametrize("device", DEVICES)
def test_custom_op_registration(rng, device):
    """Fake implementations, schema and autograd registration of both ops, and one graph."""
    q, k, v, table = random_inputs(rng, 1, 7, 9, 2, 16, 7, torch.float32, device)
    args = (q, k, v, table, 7, 3, 0.25)
    torch.library.opcheck(wt.window_attention_op, args, test_utils=("test_schema", "test_faketensor"))
    grad = torch.randn(q.shape, generator=rng).to(device)
    torch.library.opcheck(wt.window_attention_bwd_op, (grad,) + args, test_utils=("test_schema", "test_faketensor"))

    compiled = torch.compile(ak.window_attention, backend="aot_eager", fullgraph=True)  # the ops' autograd
    check_against_reference(q, k, v, table, grad, 7, 3, op=compiled)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("why", ["window", "head_dim", "dtype"])
def test_unsupported_call_falls_back_with_one_warning(rng, monkeypatch, device, why):
    monkeypatch.setattr(dispatch, "_warned", set())
    m, d, dtype = {"window": (9, 4, torch.float32), "head_dim": (3, 80, torch.float32),
                   "dtype": (3, 4, torch.float64)}[why]
    q, k, v, table = random_inputs(rng, 1, 5, 4, 2, d, m, dtype, device, dtype)
    with pytest.warns(RuntimeWarning, match="backend 'triton' cannot serve this call"):
        out = ak.window_attention(q, k, v, table, window=m, shift=m // 2, backend="triton")
    ref = reference.window_attention(q, k, v, table, window=m, shift=m // 2, scale=d**-0.5)
    torch.testing.assert_close(out, ref)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ak.window_attention(q, k, v, table, window=m, shift=m // 2, backend="triton")


MODEL_SHAPES = [  # the model's levels at 960×540: stride 2 level 3, stride 3 level 0, stride 1 level 0
    (2, 34, 60, 24, 16),
    (2, 184, 320, 3, 16),
    (2, 544, 960, 3, 16),  # 64 584 window·head programs: grid axis 0 only
]


@pytest.mark.gpu
@pytest.mark.parametrize("shape", MODEL_SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_model_shapes_bf16(rng, shape):
    q, k, v, table = random_inputs(rng, *shape, 7, torch.bfloat16, "cuda")
    qkv = torch.stack([q, k, v], dim=3)  # the model's packed layout
    grad = torch.randn(shape, generator=rng).to(torch.bfloat16).cuda()
    for shift in (0, 3):
        check_against_reference(*qkv.unbind(3), table, grad, 7, shift)
