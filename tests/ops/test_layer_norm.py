"""layer_norm: every backend against a float64 formula, forward and gradients; argument errors.

The triton cases run in the interpreter on CPU-only machines and on CUDA (marked gpu) on GPU
machines; its outputs are allocated NaN-poisoned so an unwritten element fails.
"""
import pytest
import torch

import aau_kernels as ak

tri = pytest.importorskip("aau_kernels.layer_norm.triton")

DEVICES = [
    pytest.param("cpu", marks=pytest.mark.skipif(not tri.INTERPRETING, reason="interpreter runs on CPU-only machines")),
    pytest.param("cuda", marks=pytest.mark.gpu),
]


@pytest.fixture
def poisoned(monkeypatch):
    monkeypatch.setattr(tri, "_empty", lambda shape, dtype, device: torch.full(shape, float("nan"), dtype=dtype,
                                                                                 device=device))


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
    x = x.permute(0, 3, 1, 2).contiguous().permute(0, 2, 3, 1)  # channels last of a channels-first map (PatchEmbed's)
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
    with pytest.raises(ValueError, match="x must have a channel dimension"):
        ak.layer_norm(torch.tensor(1.0), w[:1], torch.zeros(1))
    with pytest.raises(TypeError, match="x must be a torch.Tensor"):
        ak.layer_norm([1.0, 2.0], w[:2], torch.zeros(2))
    with pytest.raises(TypeError, match="out_dtype must be one of"):
        ak.layer_norm(x, w, torch.zeros(8), out_dtype=torch.int8)
