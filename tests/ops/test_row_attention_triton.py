"""Triton row_attention / row_logits against the float64 reference (forward and every gradient).

On CPU the kernels run in the Triton interpreter with 16-wide tiles, so W = 37 spans three
tiles with a ragged edge; with a GPU the same tests run on CUDA, and the suite marked ``gpu``
adds the model's sizes in half precision. Every buffer the backend allocates is filled with NaN first,
so an element a kernel forgets to write fails the comparison.
"""
import warnings

import pytest
import torch

triton = pytest.importorskip("triton")

import aau_kernels as ak  # noqa: E402
from aau_kernels import dispatch  # noqa: E402
from aau_kernels.row_attention import triton as row_triton  # noqa: E402

from .naive import naive_logits, naive_row_attention  # noqa: E402

GPU = torch.cuda.is_available()
DEVICE = "cuda" if GPU else "cpu"
TOL = {torch.float32: 1e-4, torch.float16: 5e-3, torch.bfloat16: 3e-2}  # of max |reference|


@pytest.fixture(autouse=True)
def nan_buffers(monkeypatch):
    """Poison every output and scratch buffer of the backend."""
    monkeypatch.setattr(row_triton, "_alloc",
                        lambda shape, dtype, device: torch.full(shape, float("nan"), dtype=dtype, device=device))


def inputs(rng, r, heads, wq, wk, d, p, dtype, device, table_dtype=None):
    """q, k, v as the model makes them: strided views of packed [R, W, 3, heads, d] projections."""
    packed_q = torch.randn(r, wq, 3, heads, d, generator=rng)
    packed_kv = torch.randn(r, wk, 3, heads, d, generator=rng)
    tables = 0.5 * torch.randn(2, heads, 2 * p - 1, d, generator=rng)
    packed_q, packed_kv = (t.to(device, dtype) for t in (packed_q, packed_kv))
    q = packed_q[:, :, 0].transpose(1, 2)
    k, v = (packed_kv[:, :, n].transpose(1, 2) for n in (1, 2))
    pq, pk = tables.to(device, table_dtype or dtype).unbind(0)
    assert not (q.is_contiguous() or k.is_contiguous() or v.is_contiguous())
    return q, k, v, pq, pk


def grads_of(fn, tensors, grad_out):
    leaves = [t.detach().requires_grad_(True) for t in tensors]
    out = fn(*leaves)
    return out, torch.autograd.grad(out, leaves, grad_out)


def assert_close(actual, expected, tol, name):
    """max |actual − expected| ≤ tol · max |expected| (NaN fails)."""
    err = (actual.double() - expected.double()).abs().max().item()
    bound = tol * max(expected.abs().max().item(), 1e-6)
    assert err <= bound, f"{name}: max error {err:.3g} > {bound:.3g}"


def assert_compiled_matches_eager(step, tensors):
    """torch.compile(fullgraph) of ``step`` and its gradients equal eager. Inductor's caches are
    off: a graph cached before a change to a fake would hide that change."""
    leaves = [t.detach().requires_grad_(True) for t in tensors]
    with torch._inductor.config.patch(force_disable_caches=True):
        compiled = torch.compile(step, fullgraph=True)(*leaves)
        compiled_grads = torch.autograd.grad(compiled, leaves)
    eager = step(*leaves)
    torch.testing.assert_close(compiled, eager)
    for a, b in zip(compiled_grads, torch.autograd.grad(eager, leaves)):
        torch.testing.assert_close(a, b)


def check_attention(rng, case, dtype, device, tol, table_dtype=None, scale=None):
    r, heads, wq, wk, d, p, kv_len, mask = case
    tensors = inputs(rng, r, heads, wq, wk, d, p, dtype, device, table_dtype)
    grad_out = torch.randn(r, heads, wq, d, generator=rng).to(device, dtype)
    options = dict(scale=scale, kv_len=kv_len, mask=mask)
    out, grads = grads_of(lambda *a: ak.row_attention(*a, **options, backend="triton"), tensors, grad_out)
    ref, ref_grads = grads_of(lambda *a: ak.row_attention(*a, **options, backend="torch"),
                              [t.double() for t in tensors], grad_out.double())
    assert out.dtype == dtype and all(g.dtype == t.dtype for g, t in zip(grads, tensors))
    assert_close(out, ref, tol, "out")
    for name, g, rg in zip(("dq", "dk", "dv", "dpq", "dpk"), grads, ref_grads):
        assert_close(g, rg, tol, name)


def check_logits(rng, case, dtype, device, tol, table_dtype=None, scale=None):
    r, heads, wq, wk, d, p, kv_len, mask = case
    q, k, _, pq, pk = inputs(rng, r, heads, wq, wk, d, p, dtype, device, table_dtype)
    grad_out = torch.randn(r, wq, wk, generator=rng, dtype=torch.float32).to(device)  # also at excluded pairs
    options = dict(scale=scale, kv_len=kv_len, mask=mask)
    out, grads = grads_of(lambda *a: ak.row_logits(*a, **options, backend="triton"), (q, k, pq, pk), grad_out)
    ref, ref_grads = grads_of(lambda *a: ak.row_logits(*a, **options, backend="torch"),
                              [t.double() for t in (q, k, pq, pk)], grad_out.double())
    assert out.dtype == torch.float32
    excluded = torch.isinf(ref)
    assert torch.equal(torch.isneginf(out), excluded)
    assert_close(out.masked_fill(excluded, 0), ref.masked_fill(excluded, 0), tol, "logits")
    for name, g, rg in zip(("dq", "dk", "dpq", "dpk"), grads, ref_grads):
        assert_close(g, rg, tol, name)


# --------------------------------------------------------------------------------------------
# Small cases (the interpreter on CPU: 16-wide tiles)
# --------------------------------------------------------------------------------------------

CASES = [  # r, heads, wq, wk, d, P, kv_len, mask
    (2, 2, 37, 37, 16, 37, None, None),  # three tiles, ragged edge
    (3, 1, 20, 29, 16, 33, 23, "lower"),  # Wq != Wk, kv_len < W, P > W
    (2, 2, 37, 30, 32, 40, 21, "upper"),  # queries i >= kv_len have no key
    (1, 3, 16, 16, 64, 16, None, "lower"),  # exactly one tile
    (3, 2, 9, 35, 16, 35, 35, None),  # one query tile, three key tiles
]


@pytest.mark.parametrize("case", CASES)
def test_row_attention(rng, case):
    check_attention(rng, case, torch.float32, DEVICE, TOL[torch.float32])


@pytest.mark.parametrize("case", CASES)
def test_row_logits(rng, case):
    check_logits(rng, case, torch.float32, DEVICE, TOL[torch.float32])


@pytest.mark.parametrize("case", [CASES[1], CASES[2]])
def test_row_logits_into_a_strided_out(rng, case):
    """out= fills exactly its view of a NaN buffer (the model's Sinkhorn plan) with row_logits."""
    r, heads, wq, wk, d, p, kv_len, mask = case
    q, k, _, pq, pk = inputs(rng, r, heads, wq, wk, d, p, torch.float32, DEVICE)
    buffer = torch.full((r, wq + 1, wk + 1), float("nan"), device=DEVICE)
    with torch.no_grad():
        ak.row_logits(q, k, pq, pk, kv_len=kv_len, mask=mask, out=buffer[:, :wq, :wk], backend="triton")
    ref = ak.row_logits(*(t.double() for t in (q, k, pq, pk)), kv_len=kv_len, mask=mask, backend="torch")
    excluded = torch.isinf(ref)
    assert torch.equal(torch.isneginf(buffer[:, :wq, :wk]), excluded)
    assert_close(buffer[:, :wq, :wk].masked_fill(excluded, 0), ref.masked_fill(excluded, 0), TOL[torch.float32], "out")
    assert torch.isnan(buffer[:, wq]).all() and torch.isnan(buffer[:, :, wk]).all()


@pytest.mark.parametrize("block", [32, 64])
def test_wide_tiles(rng, monkeypatch, block):
    """The GPU's 32- and 64-wide tiles (band skews, tile skipping, table partials) in the
    interpreter: two to three tiles with ragged edges."""
    monkeypatch.setattr(row_triton, "INTERPRETER_BLOCK", block)
    case = (2, 2, 2 * block + 11, 2 * block - 5, 16, 2 * block + 20, 2 * block - 9, "lower")
    check_attention(rng, case, torch.float32, DEVICE, TOL[torch.float32])
    check_logits(rng, case, torch.float32, DEVICE, TOL[torch.float32])
    check_attention(rng, (1, 1, block + 3, block + 3, 32, block + 3, None, "upper"), torch.float32, DEVICE,
                    TOL[torch.float32])


@pytest.mark.parametrize("groups", [1, 3])
def test_diagonal_groups(rng, monkeypatch, groups):
    """The backward's diagonals over one or three programs per (row chunk, head), each group's
    float32 scratch summed, scaled and cast by the finish kernel (the interpreter uses two)."""
    monkeypatch.setattr(row_triton, "DIAGONAL_GROUPS", groups)
    case = (3, 2, 37, 45, 16, 45, 40, None)  # 3 query × 3 key tiles: 5 diagonals
    check_attention(rng, case, torch.float32, DEVICE, TOL[torch.float32])
    check_logits(rng, case, torch.float32, DEVICE, TOL[torch.float32])


def test_backward_split_fills_the_gpu(monkeypatch):
    """Row chunks of one row before diagonal groups; groups only while rows alone are too few
    programs (132 SMs, the model's stride 1, 2, 3 level-0 shapes)."""
    from types import SimpleNamespace

    monkeypatch.setattr(row_triton, "interpreting", lambda: False)
    monkeypatch.setattr(torch.cuda, "get_device_properties", lambda device: SimpleNamespace(multi_processor_count=132))
    split = row_triton._backward_split
    assert split(272, 3, 29, "cuda") == (1, 2)  # stride 2: 816 (row, head) pairs < 1056 programs
    assert split(184, 3, 19, "cuda") == (1, 2)  # stride 3
    assert split(544, 3, 59, "cuda") == (2, 1)  # stride 1: enough rows, no group scratch
    assert split(4, 1, 1, "cuda") == (1, 1)  # one diagonal


@pytest.mark.parametrize("scale", [-0.4, 0.0])
def test_non_positive_scale(rng, scale):
    case = (2, 2, 37, 30, 16, 40, 25, "lower")
    check_attention(rng, case, torch.float32, DEVICE, TOL[torch.float32], scale=scale)
    check_logits(rng, case, torch.float32, DEVICE, TOL[torch.float32], scale=scale)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_inputs_float32_tables(rng, dtype):
    """Half activations with float32 tables (the model under autocast): the gradients keep
    each input's dtype."""
    case = (2, 2, 21, 21, 16, 24, 19, "lower")
    check_attention(rng, case, dtype, DEVICE, TOL[dtype], table_dtype=torch.float32)
    check_logits(rng, case, dtype, DEVICE, TOL[dtype], table_dtype=torch.float32)


def test_forward_matches_naive_loop(rng):
    q, k, v, pq, pk = inputs(rng, 2, 2, 19, 19, 16, 21, torch.float32, DEVICE)
    out = ak.row_attention(q, k, v, pq, pk, kv_len=17, mask="upper", backend="triton").cpu()
    scores = ak.row_logits(q, k, pq, pk, kv_len=17, mask="lower", backend="triton").cpu()
    args = [t.double().cpu().contiguous() for t in (q, k, v, pq, pk)]
    torch.testing.assert_close(out.double(), naive_row_attention(*args, 0.25, 17, "upper"), rtol=1e-5, atol=1e-5)
    logits, keep = naive_logits(args[0], args[1], args[3], args[4], 0.25, 17, "lower")
    torch.testing.assert_close(scores.double(), logits.sum(1).masked_fill(~keep, float("-inf")), rtol=1e-5, atol=1e-5)


def test_empty_queries_output_zero_with_zero_gradient(rng):
    q, k, v, pq, pk = (t.requires_grad_(True) for t in inputs(rng, 1, 2, 20, 20, 16, 20, torch.float32, DEVICE))
    out = ak.row_attention(q, k, v, pq, pk, kv_len=12, mask="upper", backend="triton")
    assert torch.all(out[:, :, 12:] == 0)
    out.sum().backward()
    assert torch.all(q.grad[:, :, 12:] == 0)
    assert all(torch.isfinite(t.grad).all() for t in (q, k, v, pq, pk))


def test_table_gradients_are_deterministic(rng):
    tensors = inputs(rng, 3, 1, 37, 37, 16, 37, torch.float32, DEVICE)  # two row chunks
    grad_out = torch.randn(3, 1, 37, 16, generator=rng).to(DEVICE)
    runs = [grads_of(lambda *a: ak.row_attention(*a, mask="lower", backend="triton"), tensors, grad_out)[1]
            for _ in range(2)]
    for a, b in zip(*runs):
        assert torch.equal(a, b)


def test_custom_ops_pass_opcheck(rng):
    q, k, v, pq, pk = (t.requires_grad_(True) for t in inputs(rng, 1, 1, 5, 5, 16, 5, torch.float32, DEVICE))
    torch.library.opcheck(row_triton._row_attention_op, (q, k, v, pq, pk, 0.25, 4, "lower"))
    torch.library.opcheck(row_triton._row_logits_op, (q, k, pq, pk, 0.25, 5, None))
    out = torch.empty(1, 7, 6, device=DEVICE)[:, 1:6, :5]  # [R, Wq, Wk], strided
    torch.library.opcheck(row_triton._row_logits_out_op, (q, k, pq, pk, out, 0.25, 5, "lower"))


def test_backward_fakes_match_strided_tables(rng):
    """The model passes pq, pk as transposed (and flipped) views of one projection; the
    backward ops' fake outputs must have the real outputs' strides, or torch.compile's
    training graph fails its stride check."""
    q, k, v, _, _ = inputs(rng, 1, 2, 7, 7, 16, 7, torch.float32, DEVICE)
    pq, pk = torch.randn(13, 2, 2, 16, generator=rng).to(DEVICE).unbind(1)
    pq, pk = pq.transpose(0, 1), pk.transpose(0, 1).flip(1)
    assert not (pq.is_contiguous() or pk.is_contiguous())
    out, lse = row_triton._row_attention_op(q, k, v, pq, pk, 0.25, 7, "lower")
    do = torch.randn_like(out)
    torch.library.opcheck(row_triton._row_attention_bwd_op, (do, q, k, v, pq, pk, out, lse, 0.25, 7, "lower"),
                          test_utils=("test_schema", "test_faketensor"))
    dl = torch.randn(1 * 7, 7, 7, generator=rng).to(DEVICE)
    torch.library.opcheck(row_triton._row_logits_bwd_op, (dl, q, k, pq, pk, 0.25, 7, None),
                          test_utils=("test_schema", "test_faketensor"))


@pytest.mark.filterwarnings("ignore:dynamo_pgo force disabled", "ignore:`torch.jit.script_method` is deprecated")
def test_compiled_training_step_with_strided_tables(rng):
    """torch.compile (Inductor) of forward and backward with the model's table views."""
    q, k, v, _, _ = inputs(rng, 2, 2, 19, 19, 16, 19, torch.float32, DEVICE)
    packed = torch.randn(37, 2, 2, 16, generator=rng).to(DEVICE)

    def step(q, k, v, packed):
        pq, pk = packed[:, 0].transpose(0, 1), packed[:, 1].transpose(0, 1)
        out = ak.row_attention(q, k, v, pq.flip(1), pk.flip(1), mask="lower", backend="triton")
        logits = ak.row_logits(q, k, pq, pk, mask="lower", backend="triton")
        return out.square().sum() + logits.clamp_min(-1e4).sum()

    assert_compiled_matches_eager(step, (q, k, v, packed))


def test_unsupported_calls_fall_back_with_one_warning(rng, monkeypatch):
    monkeypatch.setattr(dispatch, "_warned", set())
    q, k, v, pq, pk = inputs(rng, 1, 2, 6, 6, 8, 6, torch.float32, DEVICE)  # head dim 8
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = ak.row_attention(q, k, v, pq, pk, backend="triton")
        ak.row_attention(q, k, v, pq, pk, backend="triton")
    served = "cpp" if q.device.type == "cpu" and "cpp" in ak.available_backends() else "torch"  # the next in line
    assert [str(w.message) for w in caught if "head dim 8" in str(w.message)] == [
        "aau_kernels.row_attention: backend 'triton' cannot serve this call (head dim 8 (supported: (16, 32, 64))); "
        f"using '{served}' instead"
    ]
    torch.testing.assert_close(out, ak.row_attention(q, k, v, pq, pk, backend="torch"))


def test_unsupported_reasons(rng, monkeypatch):
    q, k, v, pq, pk = inputs(rng, 1, 1, 4, 4, 16, 4, torch.float32, DEVICE)
    options = dict(scale=0.25, kv_len=None, mask=None)
    assert row_triton.unsupported(q, k, v, pq, pk, **options) is None
    assert "float64" in row_triton.unsupported(q.double(), k, pq, pk, **options)
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    assert "CUDA" in row_triton.unsupported(q.cpu(), k.cpu(), v.cpu(), pq.cpu(), pk.cpu(), **options)


# --------------------------------------------------------------------------------------------
# GPU suite: the tile widths the GPU runs, half precision, the model's sizes
# --------------------------------------------------------------------------------------------

GPU_CASES = [  # r, heads, wq, wk, d, P, kv_len, mask, dtype (each combination compiles its kernels)
    (4, 3, 480, 480, 16, 480, None, None, torch.bfloat16),  # level 0 of 960×540 at stride 2
    (2, 1, 1024, 1024, 16, 1024, None, "lower", torch.bfloat16),
    (2, 3, 1000, 1000, 16, 1001, 999, None, torch.float16),
    (3, 24, 40, 40, 16, 40, 37, "upper", torch.bfloat16),  # level 3 at stride 3
    (3, 2, 333, 300, 32, 400, 250, "lower", torch.float16),
    (2, 2, 200, 200, 64, 256, 150, "upper", torch.bfloat16),
    (2, 2, 130, 150, 16, 150, 140, "lower", torch.float32),
]
@pytest.mark.gpu
@pytest.mark.parametrize("case", GPU_CASES)
def test_gpu_row_attention(rng, case):
    *shape, dtype = case
    check_attention(rng, shape, dtype, "cuda", TOL[dtype], table_dtype=torch.float32)


@pytest.mark.gpu
@pytest.mark.parametrize("case", GPU_CASES)
def test_gpu_row_logits(rng, case):
    *shape, dtype = case
    check_logits(rng, shape, dtype, "cuda", TOL[dtype])


@pytest.mark.gpu
def test_gpu_table_gradients_are_deterministic(rng):
    tensors = inputs(rng, 64, 3, 480, 480, 16, 480, torch.bfloat16, "cuda")
    grad_out = torch.randn(64, 3, 480, 16, generator=rng).to("cuda", torch.bfloat16)
    runs = [grads_of(lambda *a: ak.row_attention(*a, backend="triton"), tensors, grad_out)[1] for _ in range(2)]
    for a, b in zip(*runs):
        assert torch.equal(a, b)


@pytest.mark.gpu
def test_gpu_compiles_without_graph_breaks(rng):
    q, k, v, pq, pk = inputs(rng, 4, 3, 96, 96, 16, 96, torch.bfloat16, "cuda")

    def step(q, k, v, pq, pk):
        return ak.row_attention(q, k, v, pq, pk, backend="triton").sum() + ak.row_logits(
            q, k, pq, pk, mask="lower", backend="triton").clamp_min(-1e4).sum()

    assert_compiled_matches_eager(step, (q, k, v, pq, pk))
