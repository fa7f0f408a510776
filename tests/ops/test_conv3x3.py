"""conv3x3: every backend against a float64 convolution written out tap by tap, forward and
gradients, with and without lead channels; argument errors; the custom op under torch.compile; the model's context adjustment.

The triton cases run in the interpreter on CPU-only machines and on CUDA (marked gpu) on GPU
machines; its output is allocated NaN-poisoned so an unwritten element fails.
"""
import pytest
import torch
import torch.nn.functional as F

import aau_kernels as ak
from aau_kernels.conv3x3.layout import tap_rows

from .triton_cases import devices, poison

tri = pytest.importorskip("aau_kernels.conv3x3.triton")

DEVICES = devices(tri.INTERPRETING)


@pytest.fixture
def poisoned(monkeypatch):
    poison(monkeypatch, tri, torch.channels_last)


def formula(x, weight, bias, relu=False, residual=None, lead=None):
    """The definition in float64: nine shifted copies of the zero-padded input (lead channels
    first), each times its tap's weights (not torch's convolution)."""
    if lead is not None:
        x = torch.cat([lead.double(), x.double()], 1)
    x, weight = x.double(), weight.double()
    h, w = x.shape[-2:]
    padded = F.pad(x, (1, 1, 1, 1))
    out = sum(torch.einsum("nchw,oc->nohw", padded[:, :, dy:dy + h, dx:dx + w], weight[:, :, dy, dx])
              for dy in range(3) for dx in range(3))
    if bias is not None:
        out = out + bias.double()[:, None, None]
    if relu:
        out = out.clamp_min(0)
    return out if residual is None else out + residual.double()


def inputs(rng, n, c, o, h, w, dtype, device, bias=True, channels_last=True):
    x = torch.randn(n, c, h, w, generator=rng).to(dtype)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    weight = torch.randn(o, c, 3, 3, generator=rng) / (3 * c ** 0.5)
    b = 0.3 * torch.randn(o, generator=rng) if bias else None
    return x.to(device), weight.to(device), None if b is None else b.to(device)


def grads_of(fn, tensors, grad):
    leaves = [None if t is None else t.detach().requires_grad_(True) for t in tensors]
    out = fn(*leaves)
    wanted = [t for t in leaves if t is not None]
    return [out.detach(), *torch.autograd.grad(out, wanted, grad.to(out.dtype))]


# The model's channel counts (24 → 64 with a ReLU, 64 → 16 with the residual, 8 → 16) and odd
# ones (masked lanes), images narrower than a tile and several images a tile.
CASES = [(2, 24, 64, 5, 7, "relu"), (1, 64, 16, 9, 13, "residual"), (2, 8, 16, 4, 3, None),
         (3, 5, 20, 6, 11, "relu"), (1, 17, 9, 15, 10, "residual")]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("n, c, o, h, w, epilogue", CASES)
@pytest.mark.parametrize("bias", [True, False])
def test_triton_matches_float64_formula(device, n, c, o, h, w, epilogue, bias, rng, poisoned, monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # float32 products, ours and cuDNN's backward
    x, weight, b = inputs(rng, n, c, o, h, w, torch.float32, device, bias)
    residual = torch.randn(n, o, h, w, generator=rng).to(device) if epilogue == "residual" else None
    grad = torch.randn(n, o, h, w, generator=rng).to(device)
    relu = epilogue == "relu"
    ours = grads_of(lambda *t: ak.conv3x3(t[0], t[1], t[2], relu=relu, residual=t[3], backend="triton"),
                    (x, weight, b, residual), grad)
    ref = grads_of(lambda *t: formula(t[0], t[1], t[2], relu, t[3]),
                   (x.double(), weight.double(), None if b is None else b.double(),
                    None if residual is None else residual.double()), grad.double())
    assert ours[0].dtype == torch.float32 and ours[0].is_contiguous(memory_format=torch.channels_last)
    for a, e in zip(ours, ref):
        torch.testing.assert_close(a.double(), e, rtol=1e-5, atol=1e-5 * max(1.0, e.abs().max().item()))


# The model's conv1 (the disparity before 16 features), several lead channels, odd sizes.
LEAD_CASES = [(2, 1, 16, 64, 5, 7, "relu", True), (1, 3, 8, 20, 6, 9, "residual", True),
              (3, 2, 5, 16, 4, 11, None, False), (1, 7, 16, 8, 3, 5, "relu", True), (2, 1, 16, 16, 9, 13, None, False)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("n, lead_c, c, o, h, w, epilogue, bias", LEAD_CASES)
def test_triton_lead_channels_match_float64_formula(device, n, lead_c, c, o, h, w, epilogue, bias, rng, poisoned,
                                                    monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    x, weight, b = inputs(rng, n, c, o, h, w, torch.float32, device, bias)
    lead = torch.randn(n, lead_c, h, w, generator=rng).to(device)
    weight = torch.cat([torch.randn(o, lead_c, 3, 3, generator=rng).to(device), weight], 1)
    residual = torch.randn(n, o, h, w, generator=rng).to(device) if epilogue == "residual" else None
    grad = torch.randn(n, o, h, w, generator=rng).to(device)
    relu = epilogue == "relu"
    ours = grads_of(lambda *t: ak.conv3x3(t[0], t[1], t[2], relu=relu, residual=t[3], lead=t[4], backend="triton"),
                    (x, weight, b, residual, lead), grad)
    ref = grads_of(lambda *t: formula(t[0], t[1], t[2], relu, t[3], t[4]),
                   (x.double(), weight.double(), None if b is None else b.double(),
                    None if residual is None else residual.double(), lead.double()), grad.double())
    assert ours[0].is_contiguous(memory_format=torch.channels_last)
    for a, e in zip(ours, ref):
        torch.testing.assert_close(a.double(), e, rtol=1e-5, atol=1e-5 * max(1.0, e.abs().max().item()))


@pytest.mark.parametrize("device", DEVICES)
def test_triton_reads_a_tap_major_weight_without_a_copy(device, rng):
    x, weight, b = inputs(rng, 2, 16, 16, 5, 6, torch.bfloat16, device)
    lead = torch.randn(2, 1, 5, 6, generator=rng).to(torch.bfloat16).to(device)
    weight = torch.cat([torch.randn(16, 1, 3, 3, generator=rng).to(device), weight], 1)
    prepared = ak.conv3x3_tap_major(weight, torch.bfloat16)
    assert prepared.shape == weight.shape and torch.equal(prepared, weight.bfloat16())
    assert tap_rows(prepared, torch.bfloat16).data_ptr() == prepared.data_ptr()
    for dtype in (torch.float32, torch.bfloat16):  # a copy, contiguous, whether or not the dtype changes
        rows = tap_rows(weight, dtype)
        assert rows.is_contiguous() and torch.equal(rows, weight.to(dtype).permute(2, 3, 1, 0))
    torch.testing.assert_close(ak.conv3x3(x, prepared, b, lead=lead, backend="triton"),
                               ak.conv3x3(x, weight, b, lead=lead, backend="triton"), rtol=0, atol=0)


@pytest.mark.skipif(not tri.INTERPRETING, reason="CPU tensors reach the lead check in the interpreter only")
def test_triton_refuses_more_lead_channels_than_its_tile_holds():
    x, weight, lead = torch.zeros(1, 4, 3, 3), torch.zeros(2, 12, 3, 3), torch.zeros(1, 8, 3, 3)
    assert "8 lead channels > 7" in tri.unsupported(x, weight, None, None, lead, relu=False)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_triton_half_precision_rounds_once(device, dtype, rng, poisoned):
    x, weight, b = inputs(rng, 1, 24, 64, 6, 9, dtype, device, channels_last=False)  # NCHW input: copied
    residual = torch.randn(1, 64, 6, 9, generator=rng).to(dtype).to(device)
    ours = ak.conv3x3(x, weight, b, residual=residual, backend="triton")
    assert ours.dtype == dtype
    # Against the formula on the inputs as rounded to x's dtype: only the output's one rounding
    # differs, within an ulp (the interpreter's casts truncate; the GPU's round to nearest).
    exact = formula(x, weight.to(dtype), b.to(dtype), residual=residual)
    ulp = {torch.bfloat16: 2 ** -7, torch.float16: 2 ** -10}[dtype]
    assert ((ours.double() - exact).abs() <= ulp * exact.abs() + 1e-3).all()
    lead = torch.randn(1, 1, 6, 9, generator=rng).to(dtype).to(device)
    weight = torch.randn(64, 25, 3, 3, generator=rng).to(device) / 15
    ours = ak.conv3x3(x, weight, b, relu=True, lead=lead, backend="triton")
    exact = formula(x, weight.to(dtype), b.to(dtype), relu=True, lead=lead)
    assert ((ours.double() - exact).abs() <= ulp * exact.abs() + 1e-3).all()


def test_backends_agree_with_the_formula_and_each_other(rng):
    x, weight, b = inputs(rng, 2, 16, 16, 5, 6, torch.float32, "cpu")
    residual = torch.randn(2, 16, 5, 6, generator=rng)
    lead = torch.randn(2, 2, 5, 6, generator=rng)
    lead_weight = torch.cat([torch.randn(16, 2, 3, 3, generator=rng), weight], 1)
    expected = formula(x, weight, b, residual=residual)
    expected_lead = formula(x, lead_weight, b, relu=True, lead=lead)
    for backend in ak.available_backends():
        got = ak.conv3x3(x, weight, b, residual=residual, backend=backend)
        torch.testing.assert_close(got.double(), expected, rtol=1e-5, atol=1e-5)
        got = ak.conv3x3(x, lead_weight, b, relu=True, lead=lead, backend=backend)
        torch.testing.assert_close(got.double(), expected_lead, rtol=1e-5, atol=1e-5)
        assert got.is_contiguous(memory_format=torch.channels_last), backend


def test_the_reference_runs_in_x_dtype_under_autocast(rng):
    x, weight, b = inputs(rng, 1, 8, 8, 4, 4, torch.bfloat16, "cpu")
    with torch.autocast("cpu", dtype=torch.float16):
        out = ak.conv3x3(x, weight, b, backend="torch")
    assert out.dtype == torch.bfloat16


@pytest.mark.parametrize("bad, message", [
    (dict(x=torch.zeros(2, 3, 4)), r"x must have shape \[N, C, H, W\]"),
    (dict(weight=torch.zeros(4, 3, 5, 5)), r"weight must have shape \[O, C, 3, 3\] = \[O, 2, 3, 3\]"),
    (dict(bias=torch.zeros(5)), r"bias must have shape \[4\]"),
    (dict(residual=torch.zeros(1, 4, 5, 5)), r"residual must have shape \[N, O, H, W\] = \[1, 4, 5, 6\]"),
    (dict(residual=torch.zeros(1, 4, 5, 6, dtype=torch.float64)), "residual has dtype torch.float64"),
    (dict(residual=torch.zeros(1, 4, 5, 6), relu=True), "relu and residual cannot be combined"),
    (dict(relu=1), "relu must be a bool"),
    (dict(lead=torch.zeros(1, 1, 5, 5)), r"lead must have shape \[N, L, H, W\] = \[1, L, 5, 6\]"),
    (dict(lead=torch.zeros(1, 1, 5, 6, dtype=torch.float16)), "lead has dtype torch.float16"),
    (dict(lead=torch.zeros(1, 1, 5, 6)), r"weight must have shape \[O, L \+ C, 3, 3\] = \[O, 1 \+ 2, 3, 3\]"),
    (dict(x=torch.zeros(1, 2, 5, 6, dtype=torch.int32)), "x must have a floating dtype"),
])
def test_bad_arguments_are_refused(bad, message):
    args = dict(x=torch.zeros(1, 2, 5, 6), weight=torch.zeros(4, 2, 3, 3), bias=torch.zeros(4))
    args.update(bad)
    x, weight, bias = args.pop("x"), args.pop("weight"), args.pop("bias")
    with pytest.raises((ValueError, TypeError), match=message):
        ak.conv3x3(x, weight, bias, **args)


@pytest.mark.parametrize("weight, dtype, error, message", [
    (torch.zeros(4, 2, 5, 5), None, ValueError, r"weight must have shape \[O, C, 3, 3\], got \(4, 2, 5, 5\)"),
    (torch.zeros(4, 2, 3, 1), None, ValueError, r"weight must have shape \[O, C, 3, 3\], got \(4, 2, 3, 1\)"),
    (torch.zeros(4, 2, 3), None, ValueError, r"weight must have shape \[O, C, 3, 3\] \(4 dims\)"),
    (torch.zeros(4, 2, 3, 3), torch.int32, TypeError, "dtype must be one of"),
    (torch.zeros(4, 2, 3, 3), "float16", TypeError, "dtype must be one of"),
])
def test_tap_major_refuses_what_is_not_a_3x3_float_weight(weight, dtype, error, message):
    with pytest.raises(error, match=message):
        ak.conv3x3_tap_major(weight, dtype)


@pytest.mark.skipif(not tri.INTERPRETING, reason="compiles the interpreter's path on CPU")
def test_compiles_without_graph_breaks_and_matches_eager(rng):
    x, weight, b = inputs(rng, 1, 16, 16, 5, 7, torch.float32, "cpu")
    fn = torch.compile(lambda x: ak.conv3x3(x, weight, b, relu=True, backend="triton"), fullgraph=True)
    torch.testing.assert_close(fn(x), ak.conv3x3(x, weight, b, relu=True, backend="triton"))
    lead = torch.randn(1, 1, 5, 7, generator=rng)
    lead_weight = torch.cat([torch.randn(16, 1, 3, 3, generator=rng), weight], 1)
    residual = torch.randn(1, 16, 5, 7, generator=rng)

    def with_lead(x, lead):
        return ak.conv3x3(x, lead_weight, b, residual=residual, lead=lead, backend="triton")

    leaves = [t.clone().requires_grad_(True) for t in (x, lead)]
    got = torch.compile(with_lead, fullgraph=True)(*leaves)
    expected = with_lead(x, lead)
    torch.testing.assert_close(got, expected)
    grads = torch.autograd.grad(got.sum(), leaves)
    reference = grads_of(lambda x, lead: formula(x, lead_weight, b, residual=residual, lead=lead), (x, lead),
                         torch.ones_like(expected))
    for g, e in zip(grads, reference[1:]):
        torch.testing.assert_close(g.double(), e.double(), rtol=1e-5, atol=1e-5)


@pytest.mark.gpu
def test_gpu_float32_follows_cudnn_tf32_setting(rng, monkeypatch):
    """float32 runs TF32 products where cuDNN would (its default), IEEE ones where it is off."""
    x, weight, b = inputs(rng, 1, 24, 64, 40, 56, torch.float32, "cuda")
    exact = formula(x, weight, b)
    errors = {}
    for tf32 in (True, False):
        monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", tf32)
        errors[tf32] = (ak.conv3x3(x, weight, b, backend="triton").double() - exact).abs().max().item()
    scale = exact.abs().max().item()
    assert errors[False] < 1e-5 * scale < errors[True] < 1e-2 * scale


@pytest.mark.gpu
@pytest.mark.parametrize("lead_c, c", [(0, 24), (1, 16)])
def test_gpu_model_shape_matches_the_formula_and_cudnn(rng, lead_c, c):
    """The blocks' conv1, as [d, x, ones, zeros] (24 channels) and with d as the lead channel."""
    x, weight, b = inputs(rng, 1, c + lead_c, 64, 135, 240, torch.bfloat16, "cuda")
    lead = None
    if lead_c:
        lead, x = x[:, :lead_c].contiguous(memory_format=torch.channels_last), x[:, lead_c:].contiguous(
            memory_format=torch.channels_last)
    ours = ak.conv3x3(x, weight, b, relu=True, lead=lead, backend="triton")
    exact = formula(x, weight.bfloat16(), b.bfloat16(), relu=True, lead=lead)
    assert ((ours.double() - exact).abs() <= 2 ** -7 * exact.abs() + 1e-3).all()
    # cuDNN rounds the convolution to bf16 before adding the bias (which may cancel it), then
    # the ReLU: within an ulp of the convolution's magnitude of ours, not of the result's.
    cudnn = ak.conv3x3(x, weight, b, relu=True, lead=lead, backend="torch")
    convolution = formula(x, weight.bfloat16(), None, lead=lead)
    assert ((ours.double() - cudnn.double()).abs() <= 2 ** -7 * exact.abs() + 2 ** -8 * convolution.abs() + 1e-3).all()
