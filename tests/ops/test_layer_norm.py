"""layer_norm and add_layer_norm: every backend against a float64 formula, forward and gradients;
argument errors; the custom ops' registration; the model's LayerNorm and Swin block.

The triton cases run in the interpreter on CPU-only machines and on CUDA (marked gpu) on GPU
machines; its outputs are allocated NaN-poisoned so an unwritten element fails.
"""
import pytest
import torch

import aau_kernels as ak

from .triton_cases import devices, poison

tri = pytest.importorskip("aau_kernels.layer_norm.triton")

DEVICES = devices(tri.INTERPRETING)


@pytest.fixture
def poisoned(monkeypatch):
    poison(monkeypatch, tri)


def formula(x, weight, bias, eps):
    """The textbook definition in float64 (not torch's layer norm)."""
    x, weight, bias = x.double(), weight.double(), bias.double()
    mean = x.mean(-1, keepdim=True)
    var = ((x - mean) ** 2).mean(-1, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps) * weight + bias


def inputs(rng, shape, dtype, device):
    c = shape[-1]
    x = (torch.randn(shape, generator=rng) * 3 + 1.5).to(dtype).to(device)
    weight = (1 + 0.5 * torch.randn(c, generator=rng)).to(device)
    bias = (0.5 * torch.randn(c, generator=rng)).to(device)
    return x, weight, bias


def grads_of(fn, x, weight, bias, grad):
    x, weight, bias = (t.detach().requires_grad_(True) for t in (x, weight, bias))
    out = fn(x, weight, bias)
    return (out.detach(), *torch.autograd.grad(out, (x, weight, bias), grad.to(out.dtype)))


# Odd channel counts (masked lanes), several tiles with a ragged last one, one row, a wide row.
SHAPES = [(2, 5, 7, 48), (37, 33), (1, 96), (3, 130), (4, 1000)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("tile_elems", [tri.TILE_ELEMS, 256])  # 256: backward programs walk several tiles
def test_triton_matches_float64_formula(device, shape, tile_elems, rng, poisoned, monkeypatch):
    monkeypatch.setattr(tri, "TILE_ELEMS", tile_elems)
    x, weight, bias = inputs(rng, shape, torch.float32, device)
    grad = torch.randn(shape, generator=rng).to(device)
    ours = grads_of(lambda *a: ak.layer_norm(*a, eps=1e-5, backend="triton"), x, weight, bias, grad)
    ref = grads_of(lambda *a: formula(*a, 1e-5), x.double(), weight.double(), bias.double(), grad.double())
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-4 * max(1.0, b.abs().max().item()))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype, out_dtype", [(torch.bfloat16, None), (torch.float16, torch.float16),
                                              (torch.float32, torch.bfloat16)])
def test_triton_half_precision_and_out_dtype(device, dtype, out_dtype, rng, poisoned):
    x, weight, bias = inputs(rng, (3, 9, 80), dtype, device)
    grad = torch.randn(x.shape, generator=rng).to(device)
    ours = grads_of(lambda *a: ak.layer_norm(*a, out_dtype=out_dtype, backend="triton"), x, weight, bias, grad)
    expected_dtype = out_dtype or torch.float32  # half x, float32 weights: float32, as under autocast
    assert ours[0].dtype == expected_dtype and ours[1].dtype == dtype and ours[2].dtype == torch.float32
    ref = grads_of(lambda *a: formula(*a, 1e-5), x.double(), weight.double(), bias.double(),
                   grad.to(expected_dtype).double())
    tol = {torch.float32: 1e-5, torch.bfloat16: 1e-2, torch.float16: 2e-3}
    for a, b, t in zip(ours, ref, (expected_dtype, dtype, torch.float32)):
        torch.testing.assert_close(a.double(), b, rtol=tol[t], atol=tol[t] * max(1.0, b.abs().max().item()))


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_reference_backends_match_formula(backend, rng):
    x, weight, bias = inputs(rng, (5, 11, 24), torch.float32, "cpu")
    grad = torch.randn(x.shape, generator=rng)
    ours = grads_of(lambda *a: ak.layer_norm(*a, eps=1e-3, backend=backend), x, weight, bias, grad)
    ref = grads_of(lambda *a: formula(*a, 1e-3), x.double(), weight.double(), bias.double(), grad.double())
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-5 * max(1.0, b.abs().max().item()))


@pytest.mark.parametrize("device", DEVICES)
def test_non_contiguous_input(device, rng, poisoned):
    x, weight, bias = inputs(rng, (2, 6, 5, 16), torch.float32, device)
    x = x.permute(0, 3, 1, 2).contiguous().permute(0, 2, 3, 1)  # channels last of a channels-first map
    assert not x.is_contiguous()
    out = ak.layer_norm(x, weight, bias, backend="triton")
    torch.testing.assert_close(out.double(), formula(x, weight, bias, 1e-5), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_strided_weight_and_bias(device, rng, poisoned):
    x, weight, bias = inputs(rng, (5, 24), torch.float32, device)
    wide_w, wide_b = torch.stack([weight, -weight], 1), torch.stack([bias, -bias], 1)  # [C, 2]: column 0 has stride 2
    grad = torch.randn(x.shape, generator=rng).to(device)
    ours = grads_of(lambda x_, w_, b_: ak.layer_norm(x_, w_[:, 0], b_[:, 0], backend="triton"), x, wide_w, wide_b, grad)
    ref = grads_of(lambda *a: formula(*a, 1e-5), x.double(), weight.double(), bias.double(), grad.double())
    torch.testing.assert_close(ours[0].double(), ref[0], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(ours[1].double(), ref[1], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(ours[2][:, 0].double(), ref[2], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(ours[3][:, 0].double(), ref[3], rtol=1e-5, atol=1e-4)


def test_module_keeps_nn_layer_norm_state_and_autocast_dtype(rng):
    from aauformer.norm import LayerNorm

    plain = torch.nn.LayerNorm(32)
    with torch.no_grad():
        plain.weight.copy_(torch.randn(32, generator=rng))
        plain.bias.copy_(torch.randn(32, generator=rng))
    ours, feeds_linear = LayerNorm(32), LayerNorm(32, to_autocast=True)
    for module in (ours, feeds_linear):
        assert set(module.state_dict()) == set(plain.state_dict())
        module.load_state_dict(plain.state_dict())
    x = torch.randn(4, 32, generator=rng)
    torch.testing.assert_close(ours(x), plain(x))
    with torch.autocast("cpu", torch.bfloat16):
        assert feeds_linear(x).dtype == torch.bfloat16
        assert ours(x.bfloat16()).dtype == torch.float32  # CUDA autocast's rule, on every device
    torch.testing.assert_close(feeds_linear(x).float(), plain(x), rtol=1e-2, atol=1e-2)


def test_argument_errors():
    x, w = torch.randn(3, 8), torch.ones(8)
    with pytest.raises(ValueError, match=r"weight and bias must have shape \[8\]"):
        ak.layer_norm(x, torch.ones(7), torch.zeros(7))
    with pytest.raises(TypeError, match="bias has dtype torch.float16 but weight has dtype torch.float32"):
        ak.layer_norm(x, w, torch.zeros(8, dtype=torch.float16))
    with pytest.raises(ValueError, match="eps must be a positive float"):
        ak.layer_norm(x, w, torch.zeros(8), eps=0.0)
    with pytest.raises(TypeError, match="floating dtype"):
        ak.layer_norm(torch.ones(3, 8, dtype=torch.int32), w, torch.zeros(8))
    with pytest.raises(ValueError, match=r"x must have a C dimension \(\[\.\.\., C\]\), got a 0-dimensional"):
        ak.layer_norm(torch.tensor(1.0), w[:1], torch.zeros(1))
    with pytest.raises(TypeError, match="x must be a torch.Tensor"):
        ak.layer_norm([1.0, 2.0], w[:2], torch.zeros(2))
    with pytest.raises(TypeError, match="out_dtype must be one of"):
        ak.layer_norm(x, w, torch.zeros(8), out_dtype=torch.int8)


# add_layer_norm: (x + residual, layer_norm of that rounded total).

def add_grads_of(fn, x, residual, weight, bias, grad_total, grad_normed):
    """(total, normed, d_x, d_residual, d_weight, d_bias) of ``fn(x, residual, weight, bias)``."""
    leaves = [t.detach().requires_grad_(True) for t in (x, residual, weight, bias)]
    total, normed = fn(*leaves)
    grads = torch.autograd.grad((total, normed), leaves, (grad_total.to(total.dtype), grad_normed.to(normed.dtype)))
    return (total.detach(), normed.detach(), *grads)


def assert_is_torch_add(total, x, residual):
    """Bitwise torch's add, except under the interpreter, whose float32 → bfloat16 cast truncates (< 1 ulp)."""
    expected = x + residual
    assert total.dtype == expected.dtype
    if total.dtype == torch.float32 or total.is_cuda:
        assert torch.equal(total, expected)
    else:
        torch.testing.assert_close(total, expected, rtol=2**-7, atol=0)


TOLERANCE = {torch.float64: 1e-10, torch.float32: 1e-5, torch.bfloat16: 1e-2, torch.float16: 2e-3}


def assert_close_to(ours, expected, dtype):
    t = TOLERANCE[dtype]
    assert ours.dtype == dtype
    torch.testing.assert_close(ours.double(), expected, rtol=t, atol=t * max(1.0, expected.abs().max().item()))


def check_add_layer_norm(rng, shape, x_dtype, residual_dtype, out_dtype, device, backend, eps=1e-5):
    """Outputs and the four gradients against float64 at the op's own rounded total: normed is the
    formula of that total, d_x and d_residual are the total's incoming gradient plus the norm's."""
    x, weight, bias = inputs(rng, shape, x_dtype, device)
    residual = (torch.randn(shape, generator=rng) * 2 - 1).to(residual_dtype).to(device)
    grad_total, grad_normed = (torch.randn(shape, generator=rng).to(device) for _ in range(2))
    total, normed, d_x, d_residual, d_weight, d_bias = add_grads_of(
        lambda *a: ak.add_layer_norm(*a, eps=eps, out_dtype=out_dtype, backend=backend),
        x, residual, weight, bias, grad_total, grad_normed)
    assert_is_torch_add(total, x, residual)
    expected_out = out_dtype or torch.promote_types(total.dtype, weight.dtype)
    ref_normed, ref_d_norm, ref_d_weight, ref_d_bias = grads_of(
        lambda *a: formula(*a, eps), total.double(), weight.double(), bias.double(),
        grad_normed.to(expected_out).double())
    ref_d_total = grad_total.to(total.dtype).double() + ref_d_norm
    assert_close_to(normed, ref_normed, expected_out)
    assert_close_to(d_x, ref_d_total, x_dtype)
    assert_close_to(d_residual, ref_d_total, residual_dtype)
    assert_close_to(d_weight, ref_d_weight, torch.float32)
    assert_close_to(d_bias, ref_d_bias, torch.float32)


# (x, residual, out_dtype): level 0's float32 stream plus a bfloat16 branch (the output to a Linear
# in the autocast dtype, or float32), the bfloat16 levels, float32.
ADD_DTYPES = [(torch.float32, torch.bfloat16, None), (torch.float32, torch.bfloat16, torch.bfloat16),
              (torch.bfloat16, torch.bfloat16, torch.bfloat16), (torch.float32, torch.float32, None)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("shape", [(37, 33), (2, 5, 7, 48), (3, 130)])
@pytest.mark.parametrize("x_dtype, residual_dtype, out_dtype", ADD_DTYPES)
@pytest.mark.parametrize("tile_elems", [tri.TILE_ELEMS, 256])
def test_add_triton_matches_float64_formula(device, shape, x_dtype, residual_dtype, out_dtype, tile_elems, rng,
                                            poisoned, monkeypatch):
    monkeypatch.setattr(tri, "TILE_ELEMS", tile_elems)
    check_add_layer_norm(rng, shape, x_dtype, residual_dtype, out_dtype, device, "triton")


@pytest.mark.parametrize("backend", ["torch", "cpp"])
@pytest.mark.parametrize("x_dtype, residual_dtype, out_dtype", ADD_DTYPES + [(torch.float64, torch.float32, None)])
def test_add_reference_backends_match_formula(backend, x_dtype, residual_dtype, out_dtype, rng):
    check_add_layer_norm(rng, (5, 11, 24), x_dtype, residual_dtype, out_dtype, "cpu", backend, eps=1e-3)


@pytest.mark.parametrize("device", DEVICES)
def test_add_non_contiguous_inputs(device, rng, poisoned):
    x, weight, bias = inputs(rng, (2, 6, 5, 16), torch.float32, device)
    x = x.permute(0, 3, 1, 2).contiguous().permute(0, 2, 3, 1)  # channels last of a channels-first map
    residual = torch.randn(2, 16, 6, 5, generator=rng).to(device, torch.bfloat16).permute(0, 2, 3, 1)
    assert not (x.is_contiguous() or residual.is_contiguous())
    total, normed = ak.add_layer_norm(x, residual, weight, bias, backend="triton")
    assert_is_torch_add(total, x, residual)
    torch.testing.assert_close(normed.double(), formula(total, weight, bias, 1e-5), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_add_custom_ops_pass_opcheck(device, rng):
    x, weight, bias = (t.requires_grad_(True) for t in inputs(rng, (3, 5, 24), torch.float32, device))
    residual = torch.randn(x.shape, generator=rng).to(device, torch.bfloat16).requires_grad_(True)
    torch.library.opcheck(tri.add_layer_norm_op, (x, residual, weight, bias, 1e-5, torch.bfloat16))
    outputs = tri.add_layer_norm_op(x, residual, weight, bias, 1e-5, torch.bfloat16)
    total, normed, mean, rstd = (t.detach() for t in outputs)
    grad_normed, grad_total = torch.randn(x.shape, generator=rng).to(device, torch.bfloat16), torch.randn_like(total)
    for extra in ((grad_total,), ()):  # with and without the total's own gradient
        torch.library.opcheck(tri.layer_norm_bwd_op, (grad_normed, total, weight.detach(), mean, rstd, *extra))


@pytest.mark.parametrize("device", DEVICES)
def test_add_compiles_to_one_node_with_eager_gradients(device, rng):
    x, weight, bias = inputs(rng, (4, 3, 40), torch.float32, device)
    residual = torch.randn(x.shape, generator=rng).to(device, torch.bfloat16)
    leaves = [t.requires_grad_(True) for t in (x, residual, weight, bias)]
    graphs = []

    def record(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    def step(*a):
        total, normed = ak.add_layer_norm(*a, backend="triton")
        return total.sum() + (normed * normed).sum()

    eager = step(*leaves)
    eager_grads = torch.autograd.grad(eager, leaves)
    for backend in (record, "aot_eager"):  # dynamo's graph under the op's autograd, then AOT's backward on the fakes
        compiled = torch.compile(step, backend=backend, fullgraph=True)(*leaves)
        torch.testing.assert_close(compiled, eager)
        for a, b in zip(torch.autograd.grad(compiled, leaves), eager_grads):
            torch.testing.assert_close(a, b)
    op = torch.ops.aau_kernels.add_layer_norm_triton.default
    calls = [n.target for n in graphs[0].graph.nodes if n.op == "call_function" and n.target.__name__ != "getitem"]
    assert calls[0] is op and op not in calls[1:]  # the add and the norm are one node


@pytest.mark.parametrize("device", DEVICES)
def test_add_bypasses_its_ops_in_eager_mode(device, rng, monkeypatch):
    """Eager calls launch the kernels without the torch.library ops: directly without autograd,
    through an autograd.Function with it, the backward included."""
    x, weight, bias = inputs(rng, (3, 16), torch.float32, device)
    weight.requires_grad_(True)
    fused = tri._add_layer_norm

    def fail(*args):
        pytest.fail("an eager call reached a torch.library op")

    monkeypatch.setattr(fused, "op", fail)
    monkeypatch.setattr(tri, "layer_norm_bwd_op", fail)
    with torch.no_grad(), monkeypatch.context() as no_function:
        no_function.setattr(fused, "function", None)
        ak.add_layer_norm(x, x, weight, bias, backend="triton")
    _, normed = ak.add_layer_norm(x, x, weight, bias, backend="triton")
    assert type(normed.grad_fn).__name__ == "AddLayerNormTritonBackward"
    normed.square().sum().backward()
    expected = torch.autograd.grad(ak.add_layer_norm(x, x, weight, bias, backend="torch")[1].square().sum(), weight)[0]
    torch.testing.assert_close(weight.grad, expected)


def test_add_falls_back_for_float64(rng, monkeypatch):
    from aau_kernels import dispatch

    monkeypatch.setattr(dispatch, "_warned", set())
    monkeypatch.setattr(tri, "INTERPRETING", True)  # CPU tensors pass the device check
    x, weight, bias = inputs(rng, (3, 16), torch.float32, "cpu")
    residual = torch.randn(x.shape, generator=rng, dtype=torch.float64)
    with pytest.warns(RuntimeWarning, match=r"add_layer_norm: backend 'triton' cannot serve this call \(float64"):
        total, normed = ak.add_layer_norm(x, residual, weight, bias, backend="triton")
    assert total.dtype == normed.dtype == torch.float64
    torch.testing.assert_close(normed, formula(x + residual, weight, bias, 1e-5))


# The model's largest add + norm shapes (960×540 at stride 2): level 0's float32 stream plus a
# bfloat16 branch, level 1 all bfloat16; the output feeds a Linear under autocast (bfloat16).
@pytest.mark.gpu
@pytest.mark.parametrize("shape, x_dtype", [((2, 272, 480, 48), torch.float32), ((2, 136, 240, 96), torch.bfloat16)])
def test_gpu_add_bf16_at_model_shapes(shape, x_dtype, rng, poisoned):
    check_add_layer_norm(rng, shape, x_dtype, torch.bfloat16, torch.bfloat16, "cuda", "triton")


def test_swin_block_keeps_its_math():
    from aauformer.swin import SwinBlock

    torch.manual_seed(0)
    block = SwinBlock(24, 3, 7, 3, 2.0, backend="torch")
    x = torch.randn(2, 9, 11, 24)
    attn, (b, h, w, c) = block.attn, x.shape
    q, k, v = attn.qkv(block.norm1(x)).view(b, h, w, 3, attn.heads, c // attn.heads).unbind(dim=3)
    out = ak.window_attention(q, k, v, attn.table, window=attn.window, shift=block.shift, backend="torch")
    stream = x + attn.proj(out.reshape(b, h, w, c))
    assert torch.equal(block(x), stream + block.mlp(block.norm2(stream)))


def test_add_argument_errors():
    x, w, b = torch.randn(3, 8), torch.ones(8), torch.zeros(8)
    with pytest.raises(TypeError, match="residual must be a torch.Tensor"):
        ak.add_layer_norm(x, 1.0, w, b)
    with pytest.raises(ValueError, match=r"residual must have shape \[3, 8\]"):
        ak.add_layer_norm(x, torch.randn(8), w, b)  # no broadcasting
    with pytest.raises(ValueError, match=r"residual and x must have the same shape, got \(3, 7\) and \(3, 8\)"):
        ak.add_layer_norm(x, torch.randn(3, 7), w, b)
    with pytest.raises(ValueError, match="residual is on meta but x is on cpu"):
        ak.add_layer_norm(x, torch.randn(3, 8, device="meta"), w, b)
    with pytest.raises(TypeError, match="residual must have a floating dtype"):
        ak.add_layer_norm(x, torch.ones(3, 8, dtype=torch.int32), w, b)
    with pytest.raises(ValueError, match=r"weight and bias must have shape \[8\]"):  # layer_norm's own checks
        ak.add_layer_norm(x, x, torch.ones(7), torch.zeros(7))
    with pytest.raises(TypeError, match="out_dtype must be one of"):
        ak.add_layer_norm(x, x, w, b, out_dtype=torch.int8)
