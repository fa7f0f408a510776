"""mlp: every backend against a float64 Linear → erf-GELU → Linear written out, forward and
gradients of every input; half precision and autocast; the torch backend bit for bit as the
nn.Linear / nn.GELU modules it replaces; argument errors; the custom ops under torch.compile.

The triton cases run in the interpreter on CPU-only machines and on CUDA (marked gpu) on GPU
machines; its output is allocated NaN-poisoned so an unwritten element fails.
"""
import math

import pytest
import torch
import torch.nn as nn

import aau_kernels as ak

from .triton_cases import KernelRefused, devices, poison

tri = pytest.importorskip("aau_kernels.mlp.triton")

INTERPRETER = pytest.mark.skipif(not tri.INTERPRETING, reason="interpreter runs on CPU-only machines")
# (backend, device): the triton backend in the interpreter or on a GPU, the others on the CPU.
BACKENDS = [pytest.param("triton", "cpu", marks=INTERPRETER), pytest.param("triton", "cuda", marks=pytest.mark.gpu),
            pytest.param("cpp", "cpu", marks=pytest.mark.skipif("cpp" not in ak.available_backends(),
                                                                  reason="extension not built")),
            ("torch", "cpu")]


@pytest.fixture
def poisoned(monkeypatch):
    poison(monkeypatch, tri)


def formula(x, w1, b1, w2, b2, residual=None):
    """The definition in float64, the exact GELU written out with erf."""
    pre = x.double() @ w1.double().T
    if b1 is not None:
        pre = pre + b1.double()
    hidden = 0.5 * pre * (1 + torch.erf(pre / math.sqrt(2)))
    out = hidden @ w2.double().T
    if b2 is not None:
        out = out + b2.double()
    return out if residual is None else out + residual.double()


def inputs(rng, tokens, c, h, o, device, dtype=torch.float32, bias=True, residual=True):
    """(x, w1, b1, w2, b2, residual): x and the residual in ``dtype``, float32 parameters at
    nn.Linear's scale, biases large enough to move the GELU's kink."""
    x = torch.randn(*tokens, c, generator=rng).to(dtype)
    w1, w2 = torch.randn(h, c, generator=rng) / c ** 0.5, torch.randn(o, h, generator=rng) / h ** 0.5
    b1, b2 = (0.5 * torch.randn(n, generator=rng) if bias else None for n in (h, o))
    r = torch.randn(*tokens, o, generator=rng).to(dtype) if residual else None
    return [None if t is None else t.to(device) for t in (x, w1, b1, w2, b2, r)]


def grads_of(fn, tensors, grad):
    """fn's output and the gradients of every tensor given (None ones skipped)."""
    leaves = [None if t is None else t.detach().requires_grad_(True) for t in tensors]
    out = fn(*leaves)
    wanted = [t for t in leaves if t is not None]
    return [out.detach(), *torch.autograd.grad(out, wanted, grad.to(out.dtype))]


def call(backend, **options):
    return lambda x, w1, b1, w2, b2, r: ak.mlp(x, w1, b1, w2, b2, residual=r, backend=backend, **options)


# (token shape, C, H, O): the model's level-0 widths over an odd token grid, more tokens than
# a tile, odd channels and hidden units (masked lanes and a masked last hidden chunk), C ≠ O;
# the last too wide to fuse (the triton backend's norm, then cuBLAS).
CASES = [((2, 5, 7), 48, 96, 48), ((131,), 16, 32, 16), ((3, 11), 17, 45, 9), ((1, 1), 5, 70, 33),
         ((2, 3), 150, 40, 130)]


@pytest.mark.parametrize("backend, device", BACKENDS)
@pytest.mark.parametrize("tokens, c, h, o", CASES)
@pytest.mark.parametrize("bias, residual", [(True, True), (False, False), (True, False)])
def test_every_backend_matches_float64_formula(backend, device, tokens, c, h, o, bias, residual, rng, poisoned,
                                               ieee_float32):
    tensors = inputs(rng, tokens, c, h, o, device, bias=bias, residual=residual)
    grad = torch.randn(*tokens, o, generator=rng).to(device)
    ours = grads_of(call(backend), tensors, grad)
    ref = grads_of(formula, [None if t is None else t.double() for t in tensors], grad.double())
    assert ours[0].dtype == torch.float32 and ours[0].shape == (*tokens, o)
    assert [g.dtype for g in ours[1:]] == [torch.float32] * (len(ours) - 1)
    for a, e in zip(ours, ref):
        torch.testing.assert_close(a.double(), e, rtol=1e-5, atol=1e-5 * max(1.0, e.abs().max().item()))


@pytest.mark.parametrize("backend, device", BACKENDS)
def test_half_inputs_round_the_hidden_and_the_output(backend, device, rng, poisoned):
    """bf16 x and residual, float32 parameters (cast to bf16): against the formula on the rounded
    inputs, within the hidden's and the output's bf16 roundings."""
    x, w1, b1, w2, b2, r = inputs(rng, (3, 13), 24, 48, 24, device, dtype=torch.bfloat16)
    out = ak.mlp(x, w1, b1, w2, b2, residual=r, backend=backend)
    assert out.dtype == torch.bfloat16
    exact = formula(x, *(t.bfloat16() for t in (w1, b1, w2, b2)), r)
    assert ((out.double() - exact).abs() <= 2 ** -6 * exact.abs() + 2e-2).all()


@pytest.mark.parametrize("backend, device", BACKENDS)
@pytest.mark.parametrize("with_residual", [True, False])
def test_autocast_sets_the_product_dtype_and_gradients_keep_their_dtypes(backend, device, with_residual, rng, poisoned):
    """Under bf16 autocast float32 inputs multiply in bf16 (as nn.Linear would); the float32
    residual keeps the result float32; every gradient comes in its input's dtype."""
    tensors = inputs(rng, (2, 9), 32, 64, 32, device, residual=with_residual)
    tensors[1:5] = [t.bfloat16() for t in tensors[1:5]]  # bf16 parameters, float32 x and residual
    grad = torch.randn(2, 9, 32, generator=rng).to(device)
    with torch.autocast(device, dtype=torch.bfloat16):
        ours = grads_of(call(backend), tensors, grad)
    assert ours[0].dtype == (torch.float32 if with_residual else torch.bfloat16)
    assert [g.dtype for g in ours[1:]] == [t.dtype for t in tensors if t is not None]
    ref = grads_of(formula, [None if t is None else t.double() for t in tensors], grad.double())
    for a, e in zip(ours, ref):
        scale = e.abs().max().item()
        torch.testing.assert_close(a.double(), e, rtol=0, atol=3e-2 * scale)


@pytest.mark.parametrize("recompute", [False, True])
def test_torch_backend_is_the_linear_gelu_linear_modules_bit_for_bit(recompute, rng):
    """What the model's Swin blocks ran before the op (``residual + nn.Sequential(...)(x)`` under
    bf16 autocast, float32 residual): the same outputs and gradients, bit for bit."""
    modules = nn.Sequential(nn.Linear(24, 48), nn.GELU(), nn.Linear(48, 24))
    x, r = torch.randn(5, 7, 24, generator=rng).bfloat16(), torch.randn(5, 7, 24, generator=rng)
    grad = torch.randn(5, 7, 24, generator=rng)
    params = [p.detach() for p in modules.parameters()]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ours = grads_of(lambda x, r, *p: ak.mlp(x, *p, residual=r, recompute=recompute, backend="torch"),
                        (x, r, *params), grad)
        theirs = grads_of(lambda x, r, *p: r + torch.func.functional_call(modules, dict(zip(
            [n for n, _ in modules.named_parameters()], p)), (x,)), (x, r, *params), grad)
    for a, b in zip(ours, theirs):
        assert a.dtype == b.dtype and torch.equal(a, b)


def test_recompute_keeps_only_the_inputs(rng):
    """The torch backend with ``recompute`` keeps no activation for the backward (its checkpoint
    holds the inputs); the triton backend never does."""
    tensors = [t.requires_grad_(True) for t in inputs(rng, (64,), 16, 32, 16, "cpu")]
    kept = {}
    for backend, recompute in (("torch", False), ("torch", True), ("triton", False)):
        saved = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
            ak.mlp(*tensors[:5], residual=tensors[5], recompute=recompute, backend=backend)
        ids = {id(t) for t in tensors}
        kept[backend, recompute] = sum(t.numel() for t in saved if id(t) not in ids and t.numel() > 16 * 32)
    assert kept["torch", False] >= 2 * 64 * 32  # the first Linear's output and the GELU's
    assert kept["torch", True] == kept["triton", False] == 0


@pytest.mark.skipif(not tri.INTERPRETING, reason="runs the interpreter on CPU")
def test_unsupported_calls_fall_back_to_the_next_backend(rng, monkeypatch):
    x, w1, b1, w2, b2, r = inputs(rng, (3,), 8, 16, 8, "cpu", dtype=torch.float64)
    assert "float64" in tri.unsupported(x, w1, b1, w2, b2, None, None, r, eps=1e-5, dtype=torch.float64,
                                        recompute=False)
    wide = torch.zeros(3, 8200)
    assert "8200 channels > 8192" in tri.unsupported(wide, torch.zeros(16, 8200), None, torch.zeros(8, 16), None,
                                                     torch.ones(8200), torch.zeros(8200), None, eps=1e-5,
                                                     dtype=torch.float32, recompute=False)
    assert tri.unsupported(wide, torch.zeros(16, 8200), None, torch.zeros(8, 16), None, None, None, None, eps=1e-5,
                           dtype=torch.float32, recompute=False) is None
    monkeypatch.setattr(tri.dispatch, "_warned", set())  # each fallback warns once a process
    with pytest.warns(RuntimeWarning, match="backend 'triton' cannot serve this call"):
        out = ak.mlp(x, w1, b1, w2, b2, residual=r, backend="triton")
    torch.testing.assert_close(out, formula(x, w1, b1, w2, b2, r))


@pytest.mark.skipif(not tri.INTERPRETING, reason="runs the interpreter on CPU")
def test_layers_wider_than_128_channels_take_the_norm_kernel_then_the_products(rng, monkeypatch):
    """Up to 128 padded input and output channels fuse; a wider layer, with its norm, runs our
    layer norm and then the torch backend's products, and matches the formula."""
    assert tri.fuses(128, 128) and not tri.fuses(129, 16) and not tri.fuses(16, 129)
    monkeypatch.setattr(tri, "_mlp_fwd_kernel", KernelRefused())
    x, w1, b1, w2, b2, r = inputs(rng, (2, 7), 130, 24, 16, "cpu")
    nw, nb = 1 + 0.2 * torch.randn(130, generator=rng), 0.2 * torch.randn(130, generator=rng)
    out = ak.mlp(x, w1, b1, w2, b2, norm_weight=nw, norm_bias=nb, residual=r, backend="triton")
    torch.testing.assert_close(out.double(), normed_formula(x, nw, nb, w1, b1, w2, b2, r), rtol=1e-5, atol=1e-5)
    with pytest.raises(AssertionError, match="kernel was launched"):
        ak.mlp(*inputs(rng, (2, 7), 128, 24, 16, "cpu")[:5], backend="triton")


@pytest.mark.parametrize("bad, message", [
    (dict(x=torch.zeros(())), r"x must have a C dimension \(\[\.\.\., C\]\), got a 0-dimensional tensor"),
    (dict(x=None), "x must be a torch.Tensor, got NoneType"),
    (dict(w1=torch.zeros(6, 5)), r"w1 must have shape \[H, C\] = \[H, 4\]"),
    (dict(w1=torch.zeros(6, 4, 1)), r"w1 must have shape \[H, C\] \(2 dims\)"),
    (dict(w2=torch.zeros(3, 5)), r"w2 must have shape \[O, H\] = \[O, 6\]"),
    (dict(b1=torch.zeros(5)), r"b1 must have shape \[6\]"),
    (dict(b2=torch.zeros(2, 3)), r"b2 must have shape \[3\]"),
    (dict(residual=torch.zeros(2, 5, 4)), r"residual must have shape \[\.\.\., O\] = \[2, 5, 3\]"),
    (dict(b2=torch.zeros(3, dtype=torch.float64)), "b2 has dtype torch.float64 but w1 has dtype torch.float32"),
    (dict(w2=torch.zeros(3, 6, device="meta")), "w2 is on meta but w1 is on cpu"),
    (dict(residual=torch.zeros(2, 5, 3, device="meta")), "residual is on meta but x is on cpu"),
    (dict(x=torch.zeros(2, 5, 4, dtype=torch.int32)), "x must have a floating dtype"),
    (dict(w1=[[0.0] * 4] * 6), "w1 must be a torch.Tensor"),
    (dict(recompute=1), "recompute must be a bool"),
    (dict(norm_weight=torch.ones(4)), "norm_weight and norm_bias go together"),
    (dict(norm_weight=torch.ones(5), norm_bias=torch.zeros(5)), r"norm_weight must have shape \[4\]"),
    (dict(norm_weight=torch.ones(4), norm_bias=torch.zeros(4), eps=-1.0), "eps must be a positive float"),
])
def test_bad_arguments_are_refused(bad, message):
    args = dict(x=torch.zeros(2, 5, 4), w1=torch.zeros(6, 4), b1=torch.zeros(6), w2=torch.zeros(3, 6),
                b2=torch.zeros(3))
    args.update(bad)
    x, w1, b1, w2, b2 = (args.pop(k) for k in ("x", "w1", "b1", "w2", "b2"))
    with pytest.raises((ValueError, TypeError), match=message):
        ak.mlp(x, w1, b1, w2, b2, **args)


@pytest.mark.skipif(not tri.INTERPRETING, reason="compiles the interpreter's path on CPU")
def test_compiles_as_one_node_each_way_without_graph_breaks(rng):
    """Forward and backward under torch.compile(fullgraph=True): one custom-op node each, the
    same outputs and gradients as eager."""
    tensors = [t.requires_grad_(True) for t in inputs(rng, (4, 5), 16, 40, 16, "cpu")]
    graphs = []

    def backend(gm, example_inputs):
        from functorch.compile import make_boxed_func
        from torch._dynamo.backends.common import aot_autograd

        def record(graph, _):
            graphs.append(str(graph.graph))
            return make_boxed_func(graph)

        return aot_autograd(fw_compiler=record, bw_compiler=record)(gm, example_inputs)

    fn = call("triton")
    compiled = torch.compile(fn, fullgraph=True, backend=backend)
    grad = torch.randn(4, 5, 16, generator=rng)
    ours = grads_of(compiled, tensors, grad)
    eager = grads_of(fn, tensors, grad)
    for a, b in zip(ours, eager):
        torch.testing.assert_close(a, b)
    forward, backward = graphs
    assert forward.count("aau_kernels.mlp_triton.default") == 1 and "aten.mm" not in forward
    assert backward.count("aau_kernels.mlp_triton_bwd.default") == 1


@pytest.mark.gpu
def test_gpu_model_shapes_match_the_formula_and_cublas(rng):
    """The model's level 0 (the fused kernel) and level 3 (the norm kernel, then cuBLAS) in bf16 with the
    float32 residual, against the formula and the torch backend."""
    for tokens, c in (((2, 136, 240), 48), ((2, 34, 60), 384)):
        x, w1, b1, w2, b2, r = inputs(rng, tokens, c, 2 * c, c, "cuda")
        with torch.autocast("cuda", dtype=torch.bfloat16):
            ours = ak.mlp(x.bfloat16(), w1, b1, w2, b2, residual=r, backend="triton")
            cublas = ak.mlp(x.bfloat16(), w1, b1, w2, b2, residual=r, backend="torch")
        exact = formula(x.bfloat16(), *(t.bfloat16() for t in (w1, b1, w2, b2)), r)
        assert ((ours.double() - exact).abs() <= 2 ** -6 * exact.abs() + 2e-2).all()
        assert ((ours.double() - cublas.double()).abs() <= 2 ** -5 * exact.abs() + 4e-2).all()



def normed_formula(x, nw, nb, *params, eps=1e-5):
    """The layer norm written out (float64 mean and variance of each row), then :func:`formula`."""
    x = x.double()
    mean = x.mean(-1, keepdim=True)
    var = ((x - mean) ** 2).mean(-1, keepdim=True)
    return formula((x - mean) / torch.sqrt(var + eps) * nw.double() + nb.double(), *params)


@pytest.mark.parametrize("device", devices(tri.INTERPRETING))
@pytest.mark.parametrize("tokens, c, h, o", [((2, 5, 7), 48, 96, 48), ((3, 11), 17, 45, 9), ((3, 5), 136, 50, 24)])
def test_norm_prologue_matches_the_formula_with_every_gradient(device, tokens, c, h, o, rng, poisoned, ieee_float32):
    """The layer norm in the kernel's prologue, x the residual too (the model's stream), against
    the float64 formula, gradients of x, the parameters and the norm's."""
    x, w1, b1, w2, b2, _ = inputs(rng, tokens, c, h, o, device, residual=False)
    x = x * 3 + 1  # a mean and a scale for the norm to remove
    nw, nb = (1 + 0.2 * torch.randn(c, generator=rng)).to(device), (0.2 * torch.randn(c, generator=rng)).to(device)
    residual = torch.randn(*tokens, o, generator=rng).to(device)
    grad = torch.randn(*tokens, o, generator=rng).to(device)
    tensors = (x, w1, b1, w2, b2, nw, nb, residual)
    ours = grads_of(lambda x, w1, b1, w2, b2, nw, nb, r: ak.mlp(x, w1, b1, w2, b2, norm_weight=nw, norm_bias=nb,
                                                               residual=r, backend="triton"), tensors, grad)
    ref = grads_of(lambda x, w1, b1, w2, b2, nw, nb, r: normed_formula(x, nw, nb, w1, b1, w2, b2, r),
                   [t.double() for t in tensors], grad.double())
    for name, a, e in zip(["out", "x", "w1", "b1", "w2", "b2", "nw", "nb", "r"], ours, ref):
        torch.testing.assert_close(a.double(), e, rtol=2e-5, atol=2e-5 * max(1.0, e.abs().max().item()), msg=name)


def test_norm_prologue_on_the_torch_backend_is_the_norm_then_the_mlp_bit_for_bit(rng):
    """What the model computed before: LayerNorm(to_autocast=True), then the MLP, then the add."""
    from aauformer.norm import LayerNorm

    x, w1, b1, w2, b2, _ = inputs(rng, (4, 9), 24, 48, 24, "cpu", residual=False)
    norm = LayerNorm(24, "torch", to_autocast=True)
    with torch.no_grad():
        norm.weight.normal_(1, 0.2, generator=rng)
    for autocast in (False, True):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            expected = x + ak.mlp(norm(x), w1, b1, w2, b2, backend="torch")
            got = ak.mlp(x, w1, b1, w2, b2, norm_weight=norm.weight, norm_bias=norm.bias, residual=x, backend="torch")
        assert got.dtype == torch.float32 and torch.equal(got, expected)
