"""linear: every backend against a float64 formula (the layer norm written out), forward and
gradients; dtypes under autocast; argument errors; the custom op under torch.compile.

The triton cases run in the interpreter on CPU-only machines and on CUDA (marked gpu) on GPU
machines; its output is allocated NaN-poisoned so an unwritten element fails.
"""
import pytest
import torch

import aau_kernels as ak

from .triton_cases import KernelRefused, devices, poison

tri = pytest.importorskip("aau_kernels.linear.triton")

DEVICES = devices(tri.INTERPRETING)


@pytest.fixture
def poisoned(monkeypatch):
    poison(monkeypatch, tri)


def formula(x, weight, bias, norm_weight, norm_bias, residual, eps=1e-5):
    """The definition in float64: mean and variance of each row by their sums, then the product."""
    x = x.double()
    if norm_weight is not None:
        mean = x.sum(-1, keepdim=True) / x.shape[-1]
        var = ((x - mean) ** 2).sum(-1, keepdim=True) / x.shape[-1]
        x = (x - mean) / torch.sqrt(var + eps) * norm_weight.double() + norm_bias.double()
    out = torch.einsum("...k,nk->...n", x, weight.double())
    if bias is not None:
        out = out + bias.double()
    return out if residual is None else out + residual.double()


def inputs(rng, lead, k, n, device, bias=True, norm=True, residual=True, dtype=torch.float32):
    x = (torch.randn(*lead, k, generator=rng) * 2 + 0.5).to(dtype)
    weight = torch.randn(n, k, generator=rng) / k ** 0.5
    tensors = dict(
        x=x, weight=weight.to(dtype), bias=0.3 * torch.randn(n, generator=rng) if bias else None,
        norm_weight=1 + 0.2 * torch.randn(k, generator=rng) if norm else None,
        norm_bias=0.2 * torch.randn(k, generator=rng) if norm else None,
        residual=torch.randn(*lead, n, generator=rng) if residual else None)
    if bias:
        tensors["bias"] = tensors["bias"].to(dtype)
    return {name: None if t is None else t.to(device) for name, t in tensors.items()}


def call(t, backend):
    return ak.linear(t["x"], t["weight"], t["bias"], norm_weight=t["norm_weight"], norm_bias=t["norm_bias"],
                     residual=t["residual"], backend=backend)


# The model's shapes in miniature (48 → 144 qkv, 48 → 48 proj with the residual, PatchMerging's
# 192 → 96 without a bias) and odd ones: rows not a multiple of a tile, K and N not powers of two.
# 192 and 130 input features are too wide for the fused tile: the norm kernel, then the product.
CASES = [((2, 5, 7), 48, 144, True, True, False), ((37,), 48, 48, True, False, True),
         ((3, 11), 192, 96, False, True, False), ((1, 9, 10), 20, 33, True, True, True),
         ((130,), 5, 70, False, False, True), ((2, 13), 130, 20, True, True, True)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("lead, k, n, bias, norm, residual", CASES)
def test_triton_matches_float64_formula(device, lead, k, n, bias, norm, residual, rng, poisoned, ieee_float32):
    t = inputs(rng, lead, k, n, device, bias, norm, residual)
    grad = torch.randn(*lead, n, generator=rng).to(device)
    names = [name for name, v in t.items() if v is not None]
    leaves = {name: v.detach().requires_grad_(True) for name, v in t.items() if v is not None}
    out = call({**t, **leaves}, "triton")
    got = [out.detach(), *torch.autograd.grad(out, [leaves[n] for n in names], grad)]
    leaves64 = {name: v.detach().double().requires_grad_(True) for name, v in t.items() if v is not None}
    full = {**{name: None for name in t}, **leaves64}
    exact = formula(full["x"], full["weight"], full["bias"], full["norm_weight"], full["norm_bias"], full["residual"])
    want = [exact.detach(), *torch.autograd.grad(exact, [leaves64[n] for n in names], grad.double())]
    assert out.dtype == torch.float32 and out.shape == (*lead, n)
    for name, a, e in zip(["out"] + names, got, want):
        torch.testing.assert_close(a.double(), e, rtol=1e-5, atol=1e-5 * max(1.0, e.abs().max().item()), msg=name)


@pytest.mark.parametrize("device", DEVICES)
def test_autocast_products_in_half_with_a_float32_stream(device, rng, poisoned):
    """Under bf16 autocast the norm's output and the product are bf16 and the float32 residual
    keeps the result float32 (the model's residual stream); without a residual the result is
    bf16. Both within bf16 rounding of the formula on the bf16-rounded weights."""
    t = inputs(rng, (3, 40), 48, 48, device)
    exact = formula(t["x"], t["weight"].bfloat16(), t["bias"].bfloat16(), t["norm_weight"], t["norm_bias"],
                    t["residual"])
    with torch.autocast(torch.device(device).type, dtype=torch.bfloat16):
        streamed = call(t, "triton")
        branch = call({**t, "residual": None}, "triton")
        reference = call(t, "torch")
    assert streamed.dtype == reference.dtype == torch.float32 and branch.dtype == torch.bfloat16
    scale = exact.abs().max().item()
    assert (streamed.double() - exact).abs().max().item() < 2e-2 * scale
    assert (branch.double() - (exact - t["residual"].double())).abs().max().item() < 2e-2 * scale
    assert (streamed.double() - reference.double()).abs().max().item() < 2e-2 * scale


def test_backends_agree_with_the_formula(rng):
    t = inputs(rng, (4, 6), 24, 40, "cpu")
    exact = formula(*t.values())
    for backend in ak.available_backends():
        torch.testing.assert_close(call(t, backend).double(), exact, rtol=1e-5, atol=1e-5)


def test_the_torch_backend_is_the_layer_norm_then_the_linear(rng):
    """Bitwise what the model computed before this op: ``layer_norm`` into the autocast dtype,
    then ``nn.Linear`` under autocast, then the add."""
    t = inputs(rng, (5, 7), 48, 96, "cpu")
    linear = torch.nn.Linear(48, 96)
    linear.weight.data.copy_(t["weight"])
    linear.bias.data.copy_(t["bias"])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        normed = ak.layer_norm(t["x"], t["norm_weight"], t["norm_bias"], out_dtype=torch.bfloat16, backend="torch")
        expected = t["residual"] + linear(normed)
        got = call(t, "torch")
    assert torch.equal(got, expected)


@pytest.mark.parametrize("bad, message", [
    (dict(weight=torch.zeros(4, 5)), r"x's last dimension \(6\) must match weight's input features"),
    (dict(bias=torch.zeros(5)), r"bias must have shape \[4\]"),
    (dict(norm_weight=torch.ones(6)), "norm_weight and norm_bias go together"),
    (dict(norm_weight=torch.ones(5), norm_bias=torch.zeros(5)), r"norm_weight must have shape \[6\]"),
    (dict(norm_weight=torch.ones(6), norm_bias=torch.zeros(6), eps=0.0), "eps must be a positive float"),
    (dict(residual=torch.zeros(3, 5)), r"residual must have shape \[\.\.\., N\] = \[3, 4\]"),
    (dict(residual=torch.zeros(3, 4, device="meta")), "residual is on meta but x is on cpu"),
    (dict(weight=torch.zeros(4, 6, dtype=torch.float64)), "must have one dtype"),
    (dict(x=torch.zeros(3, 6, dtype=torch.int32)), "x must have a floating dtype"),
    (dict(x=[0.0] * 6), "x must be a torch.Tensor, got list"),
    (dict(x=torch.zeros(())), r"x must have a K dimension \(\[\.\.\., K\]\), got a 0-dimensional tensor"),
])
def test_bad_arguments_are_refused(bad, message):
    args = dict(x=torch.zeros(3, 6), weight=torch.zeros(4, 6), bias=torch.zeros(4))
    args.update(bad)
    x, weight, bias = args.pop("x"), args.pop("weight"), args.pop("bias")
    with pytest.raises((ValueError, TypeError), match=message):
        ak.linear(x, weight, bias, **args)


@pytest.mark.skipif(not tri.INTERPRETING, reason="compiles the interpreter's path on CPU")
def test_compiles_without_graph_breaks_and_matches_eager(rng):
    t = inputs(rng, (2, 9), 16, 24, "cpu")
    fn = torch.compile(lambda x: call({**t, "x": x}, "triton"), fullgraph=True)
    torch.testing.assert_close(fn(t["x"]), call(t, "triton"))


@pytest.mark.skipif(not tri.INTERPRETING, reason="the interpreter accepts CPU tensors")
def test_rows_too_wide_for_a_64_row_tile_take_the_norm_kernel_then_the_product(rng, monkeypatch):
    """At most 128 padded input features in half precision and 64 in float32 fuse (a tile of 64
    rows); wider rows run our layer norm, then the product and the add, and match the formula."""
    assert tri.fuses(128, torch.bfloat16) and not tri.fuses(129, torch.bfloat16)
    assert tri.fuses(64, torch.float32) and not tri.fuses(65, torch.float32)
    monkeypatch.setattr(tri, "_linear_fwd_kernel", KernelRefused())
    wide = inputs(rng, (3, 7), 65, 24, "cpu")
    torch.testing.assert_close(call(wide, "triton").double(), formula(*wide.values()), rtol=1e-5, atol=1e-5)
    with pytest.raises(AssertionError, match="kernel was launched"):
        call(inputs(rng, (3, 7), 64, 24, "cpu"), "triton")


@pytest.mark.skipif(not tri.INTERPRETING, reason="the interpreter accepts CPU tensors")
def test_wide_rows_are_declined_only_where_the_norm_kernel_declines_them():
    def reason(k, norm):
        ones = torch.ones(k) if norm else None
        return tri.unsupported(torch.empty(3, k), torch.empty(4, k), None, ones, None if ones is None else ones * 0,
                               None, eps=1e-5)

    assert reason(8192, True) is None and reason(9000, False) is None
    assert "8193 channels > 8192" in reason(8193, True)
