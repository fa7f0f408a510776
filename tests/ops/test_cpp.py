"""The cpp backend (C++ CPU extension) against the naive formulations and the float64 reference.

Every kernel buffer is NaN-filled before the kernel runs (``poisoned_buffers``), so an element a
kernel forgets to write shows up as NaN. float64 runs natively in the extension (compared at
1e-10); float32 is compared against the float64 reference at float32 tolerances. Skipped when
the extension is not built, except the test that the package works without it.
"""
import importlib
import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import aau_kernels as ak
from aau_kernels import dispatch

from .naive import naive_logits, naive_row_attention, naive_sinkhorn, naive_window_attention

BUILT = importlib.util.find_spec("aau_kernels._C") is not None
needs_ext = pytest.mark.skipif(not BUILT, reason="the C++ extension aau_kernels._C is not built")
CPP_MODULES = [f"aau_kernels.{op}.cpp" for op in ("window_attention", "row_attention", "sinkhorn")]
F64 = dict(rtol=1e-10, atol=1e-10)
F32 = dict(rtol=2e-5, atol=2e-5)


@pytest.fixture(autouse=True)
def poisoned_buffers(monkeypatch):
    """Every buffer the kernels fill starts as NaN."""
    if not BUILT:
        return
    for name in CPP_MODULES:
        module = importlib.import_module(name)
        monkeypatch.setattr(module, "new_buffer", lambda shape, dtype: torch.full(shape, float("nan"), dtype=dtype))


def grads(out, inputs, weight):
    """Gradients of Σ out·weight (finite entries of out only) w.r.t. inputs."""
    loss = (out.masked_fill(torch.isinf(out), 0.0) * weight.to(out.dtype)).sum()
    return torch.autograd.grad(loss, inputs)


def compare_with_reference(op, tensors, kwargs, dtype, weight):
    """op through cpp on `dtype` copies vs the torch backend in float64: values and all gradients."""
    ref_in = [t.detach().double().requires_grad_(True) for t in tensors]
    cpp_in = [t.detach().to(dtype).requires_grad_(True) for t in tensors]
    ref = op(*ref_in, **kwargs, backend="torch")
    out = op(*cpp_in, **kwargs, backend="cpp")
    assert out.dtype == dtype
    tol = F64 if dtype == torch.float64 else F32
    assert torch.equal(torch.isinf(out), torch.isinf(ref))
    torch.testing.assert_close(out.double(), ref, **tol)
    for g, g_ref in zip(grads(out, cpp_in, weight), grads(ref, ref_in, weight)):
        assert g.dtype == dtype
        torch.testing.assert_close(g.double(), g_ref, **tol)


# ---------------------------------------------------------------- window attention

WINDOW_CASES = [  # b, h, w, heads, d, window
    (1, 5, 7, 2, 3, 3),  # not multiples of M
    (2, 9, 6, 3, 4, 4),  # batch > 1, one side a multiple
    (1, 3, 11, 1, 5, 4),  # H smaller than M
    (1, 2, 2, 2, 3, 3),  # H and W smaller than M
    (2, 7, 7, 2, 2, 7),  # exactly one window
    (1, 16, 19, 2, 17, 7),  # the model's M, several windows, d beyond one vector
]


def window_inputs(rng, b, h, w, heads, d, m):
    q, k, v = (torch.randn(b, h, w, heads, d, generator=rng, dtype=torch.float64) for _ in range(3))
    return q, k, v, torch.randn((2 * m - 1) ** 2, heads, generator=rng, dtype=torch.float64)


@needs_ext
@pytest.mark.parametrize("case", WINDOW_CASES)
@pytest.mark.parametrize("shifted", [False, True])
def test_window_attention_matches_naive(rng, case, shifted):
    b, h, w, heads, d, m = case
    q, k, v, table = window_inputs(rng, *case)
    shift = m // 2 if shifted else 0
    out = ak.window_attention(q, k, v, table, window=m, shift=shift, scale=0.6, backend="cpp")
    torch.testing.assert_close(out, naive_window_attention(q, k, v, table, m, shift, 0.6), **F64)


@needs_ext
@pytest.mark.parametrize("case", WINDOW_CASES)
@pytest.mark.parametrize("shifted", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_window_attention_gradients(rng, case, shifted, dtype):
    q, k, v, table = window_inputs(rng, *case)
    m = case[-1]
    weight = torch.randn(q.shape, generator=rng, dtype=torch.float64)
    kwargs = dict(window=m, shift=m // 2 if shifted else 0)
    compare_with_reference(ak.window_attention, (q, k, v, table), kwargs, dtype, weight)


@needs_ext
@pytest.mark.parametrize("shift", [0, 1])
def test_window_attention_gradcheck(rng, shift):
    tensors = [t.requires_grad_(True) for t in window_inputs(rng, 1, 4, 5, 2, 2, 3)]
    assert torch.autograd.gradcheck(
        lambda *a: ak.window_attention(*a, window=3, shift=shift, backend="cpp"), tuple(tensors)
    )


@needs_ext
def test_window_attention_reads_strided_views(rng):
    """q, k, v as views of a packed [..., 3, heads, d] projection, a transposed table."""
    qkv = torch.randn(2, 9, 10, 3, 2, 5, generator=rng, dtype=torch.float64)
    q, k, v = qkv.unbind(dim=3)
    table = torch.randn(2, 169, generator=rng, dtype=torch.float64).t()
    assert not (q.is_contiguous() or table.is_contiguous())
    out = ak.window_attention(q, k, v, table, window=7, shift=3, backend="cpp")
    ref = naive_window_attention(q.contiguous(), k.contiguous(), v.contiguous(), table.contiguous(), 7, 3, 5**-0.5)
    torch.testing.assert_close(out, ref, **F64)


# ---------------------------------------------------------------- row attention / row_logits

ROW_CASES = [  # r, heads, wq, wk, d, P, kv_len, mask
    (3, 2, 7, 7, 4, 7, None, None),  # odd W
    (2, 3, 9, 9, 3, 9, 6, "lower"),  # kv_len with the lower mask
    (2, 1, 5, 8, 2, 11, None, "upper"),  # Wq != Wk, P > W
    (1, 2, 8, 8, 5, 8, 5, "upper"),  # queries i >= kv_len have no key
    (2, 2, 6, 4, 3, 6, 3, None),  # Wq > Wk
    (2, 2, 37, 30, 17, 40, 27, "lower"),  # several query tiles and key vectors
]


def row_inputs(rng, r, heads, wq, wk, d, p):
    q = torch.randn(r, heads, wq, d, generator=rng, dtype=torch.float64)
    k, v = (torch.randn(r, heads, wk, d, generator=rng, dtype=torch.float64) for _ in range(2))
    pq, pk = (torch.randn(heads, 2 * p - 1, d, generator=rng, dtype=torch.float64) for _ in range(2))
    return q, k, v, pq, pk


@needs_ext
@pytest.mark.parametrize("case", ROW_CASES)
def test_row_attention_matches_naive(rng, case):
    *shape, kv_len, mask = case
    q, k, v, pq, pk = row_inputs(rng, *shape)
    out = ak.row_attention(q, k, v, pq, pk, scale=-0.4, kv_len=kv_len, mask=mask, backend="cpp")
    torch.testing.assert_close(out, naive_row_attention(q, k, v, pq, pk, -0.4, kv_len, mask), **F64)


@needs_ext
@pytest.mark.parametrize("case", ROW_CASES)
def test_row_logits_matches_naive(rng, case):
    *shape, kv_len, mask = case
    q, k, _, pq, pk = row_inputs(rng, *shape)
    out = ak.row_logits(q, k, pq, pk, scale=0.7, kv_len=kv_len, mask=mask, backend="cpp")
    logits, keep = naive_logits(q, k, pq, pk, 0.7, kv_len, mask)
    torch.testing.assert_close(out, logits.sum(1).masked_fill(~keep, float("-inf")), **F64)


@needs_ext
@pytest.mark.parametrize("case", ROW_CASES)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_row_attention_gradients(rng, case, dtype):
    *shape, kv_len, mask = case
    tensors = row_inputs(rng, *shape)
    weight = torch.randn(tensors[0].shape, generator=rng, dtype=torch.float64)
    compare_with_reference(ak.row_attention, tensors, dict(kv_len=kv_len, mask=mask), dtype, weight)


@needs_ext
@pytest.mark.parametrize("case", ROW_CASES)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_row_logits_gradients(rng, case, dtype):
    *shape, kv_len, mask = case
    q, k, _, pq, pk = row_inputs(rng, *shape)
    weight = torch.randn(q.shape[0], q.shape[2], k.shape[2], generator=rng, dtype=torch.float64)
    compare_with_reference(ak.row_logits, (q, k, pq, pk), dict(kv_len=kv_len, mask=mask), dtype, weight)


@needs_ext
@pytest.mark.parametrize("kv_len,mask", [(None, None), (4, "lower"), (3, "upper")])
def test_row_ops_gradcheck(rng, kv_len, mask):
    q, k, v, pq, pk = (t.requires_grad_(True) for t in row_inputs(rng, 2, 2, 5, 5, 2, 6))
    kwargs = dict(kv_len=kv_len, mask=mask, backend="cpp")

    def finite_logits(*args):
        out = ak.row_logits(*args, **kwargs)
        return out.masked_fill(torch.isinf(out), 0.0)

    assert torch.autograd.gradcheck(lambda *a: ak.row_attention(*a, **kwargs), (q, k, v, pq, pk))
    assert torch.autograd.gradcheck(finite_logits, (q, k, pq, pk))


@needs_ext
def test_row_attention_empty_rows_are_zero(rng):
    q, k, v, pq, pk = (t.requires_grad_(True) for t in row_inputs(rng, 1, 2, 9, 9, 3, 9))
    out = ak.row_attention(q, k, v, pq, pk, kv_len=5, mask="upper", backend="cpp")
    assert torch.all(out[:, :, 5:] == 0)
    out.sum().backward()
    assert all(torch.isfinite(t.grad).all() for t in (q, k, v, pq, pk))
    assert torch.all(q.grad[:, :, 5:] == 0) and torch.all(k.grad[:, :, 5:] == 0) and torch.all(v.grad[:, :, 5:] == 0)


@needs_ext
def test_row_ops_read_strided_views(rng):
    """The model's layout: q, k, v are transposed views of one packed [N, H, W, 3, heads, d]."""
    x = torch.randn(2, 3, 11, 3, 2, 4, generator=rng, dtype=torch.float64)
    q, k, v = (t.flatten(0, 1).transpose(1, 2) for t in x.unbind(dim=3))
    tables = torch.randn(2, 21, 2, 4, generator=rng, dtype=torch.float64)
    pq, pk = tables[..., 0, :].flip(1), tables[..., 1, :]
    assert not (q.is_contiguous() or pk.is_contiguous())
    dense = [t.contiguous() for t in (q, k, v, pq, pk)]
    out = ak.row_attention(q, k, v, pq, pk, kv_len=9, backend="cpp")
    torch.testing.assert_close(out, naive_row_attention(*dense, 0.5, 9, None), **F64)
    scores = ak.row_logits(q, k, pq, pk, mask="lower", backend="cpp")
    torch.testing.assert_close(scores, ak.row_logits(*dense[:2], *dense[3:], mask="lower", backend="torch"), **F64)


@needs_ext
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_low_precision_is_computed_in_float32(rng, dtype):
    """Half-precision activations (float32 tables): outputs and gradients in the input dtypes."""
    q, k, v, pq, pk = row_inputs(rng, 2, 2, 6, 6, 4, 6)
    cases = [
        (ak.window_attention, window_inputs(rng, 1, 6, 7, 2, 4, 3), dict(window=3, shift=1), dtype),
        (ak.row_attention, (q, k, v, pq, pk), dict(mask="lower"), dtype),
        (ak.row_logits, (q, k, pq, pk), {}, torch.float32),
        (ak.sinkhorn, (torch.randn(2, 5, 4, generator=rng), torch.tensor(0.3)), dict(iters=5), torch.float32),
    ]
    for op, tensors, kwargs, out_dtype in cases:
        *activations, last = tensors
        inputs = [t.to(dtype).requires_grad_(True) for t in activations] + [last.float().requires_grad_(True)]
        out = op(*inputs, **kwargs, backend="cpp")
        assert out.dtype == out_dtype
        ref = op(*(t.detach().double() for t in inputs), **kwargs, backend="torch")
        torch.testing.assert_close(out.double(), ref, rtol=2e-2, atol=2e-2)
        out.masked_fill(torch.isinf(out), 0.0).float().sum().backward()
        assert all(t.grad.dtype == t.dtype and torch.isfinite(t.grad).all() for t in inputs)


# ---------------------------------------------------------------- sinkhorn

SINKHORN_CASES = [(3, 5, 5, 10), (2, 4, 7, 3), (1, 1, 1, 5), (2, 9, 2, 0), (2, 23, 19, 10)]  # r, n, m, iters


def masked_scores(rng, r, n, m, kind):
    scores = torch.randn(r, n, m, generator=rng, dtype=torch.float64) * 3
    if kind == "triangular":
        scores = scores.masked_fill(torch.ones(n, m, dtype=torch.bool).triu(1), float("-inf"))
    elif kind == "empty rows" and n > 2 and m > 1:
        scores[:, 1, :] = float("-inf")
        scores[:, :, m // 2] = float("-inf")
    return scores


@needs_ext
@pytest.mark.parametrize("r,n,m,iters", SINKHORN_CASES)
@pytest.mark.parametrize("kind", ["dense", "triangular", "empty rows"])
def test_sinkhorn_matches_naive(rng, r, n, m, iters, kind):
    scores = masked_scores(rng, r, n, m, kind)
    phi = torch.randn((), generator=rng, dtype=torch.float64)
    out = ak.sinkhorn(scores, phi, iters=iters, backend="cpp")
    ref = naive_sinkhorn(scores, phi, iters)
    assert torch.equal(torch.isinf(out), torch.isinf(ref))
    torch.testing.assert_close(out, ref, **F64)


@needs_ext
@pytest.mark.parametrize("r,n,m,iters", SINKHORN_CASES)
@pytest.mark.parametrize("kind", ["dense", "triangular", "empty rows"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sinkhorn_gradients(rng, r, n, m, iters, kind, dtype):
    scores = masked_scores(rng, r, n, m, kind)
    phi = torch.randn((), generator=rng, dtype=torch.float64)
    weight = torch.randn(r, n + 1, m + 1, generator=rng, dtype=torch.float64)

    def plan(s, p, backend):  # the model's use: exp of the log plan
        return ak.sinkhorn(s, p, iters=iters, backend=backend).exp()

    ref_in = [t.clone().requires_grad_(True) for t in (scores, phi)]
    cpp_in = [t.to(dtype).requires_grad_(True) for t in (scores, phi)]
    ref, out = plan(*ref_in, "torch"), plan(*cpp_in, "cpp")
    tol = F64 if dtype == torch.float64 else F32
    torch.testing.assert_close(out.double(), ref, **tol)
    for g, g_ref in zip(grads(out, cpp_in, weight), grads(ref, ref_in, weight)):
        assert g.dtype == dtype and torch.isfinite(g).all()
        torch.testing.assert_close(g.double(), g_ref, **tol)


@needs_ext
def test_sinkhorn_backward_keeps_log_t_not_the_scores(rng):
    """The scores may change after the forward (the backward rebuilds them from log T, as the
    triton backend does): the gradient is that of the scores the forward saw."""
    base = masked_scores(rng, 2, 6, 5, "triangular").requires_grad_(True)
    phi = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 7, 6, generator=rng, dtype=torch.float64)
    ref_in = [base.detach().clone().requires_grad_(True), phi.detach().clone().requires_grad_(True)]
    ref = ak.sinkhorn(*ref_in, iters=6, backend="torch").exp()
    scores = base * 1.0  # a non-leaf that a saved-tensor version check would guard
    out = ak.sinkhorn(scores, phi, iters=6, backend="cpp").exp()
    with torch.no_grad():
        scores.add_(1.0)
    for g, g_ref in zip(grads(out, [base, phi], weight), grads(ref, ref_in, weight)):
        torch.testing.assert_close(g, g_ref, **F64)


@needs_ext
def test_sinkhorn_gradcheck(rng):
    scores = masked_scores(rng, 2, 4, 3, "triangular").requires_grad_(True)
    phi = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    # on the plan exp(log T): finite differences of −inf entries of log T are undefined
    assert torch.autograd.gradcheck(lambda s, p: ak.sinkhorn(s, p, iters=4, backend="cpp").exp(), (scores, phi))


@needs_ext
def test_sinkhorn_reads_strided_scores(rng):
    base = torch.randn(4, 9, 8, generator=rng, dtype=torch.float64)
    scores = base.transpose(1, 2)[::2]  # [2, 8, 9], no unit stride
    phi = torch.tensor([0.3], dtype=torch.float64)  # one element, not 0-d
    out = ak.sinkhorn(scores, phi, iters=5, backend="cpp")
    torch.testing.assert_close(out, naive_sinkhorn(scores.contiguous(), phi.item(), 5), **F64)


# ---------------------------------------------------------------- registration, determinism, fallback


@needs_ext
def test_auto_picks_cpp_for_cpu_tensors(monkeypatch):
    monkeypatch.delenv(dispatch.ENV_VAR, raising=False)
    assert "cpp" in ak.available_backends()
    s = torch.randn(1, 2, 3)
    fn = dispatch.resolve("sinkhorn", None, s.device, (s, torch.tensor(0.0)), dict(iters=2))
    assert fn is importlib.import_module("aau_kernels.sinkhorn.cpp").sinkhorn
    meta = torch.empty(1, 2, 3, device="meta")
    assert "CPU tensors" in importlib.import_module("aau_kernels.sinkhorn.cpp").unsupported(meta, meta, iters=2)


@needs_ext
def test_custom_ops_pass_opcheck(rng):
    """Schema, fake (meta) implementation and autograd registration of every forward op."""
    q, k, v, table = (t.requires_grad_(True) for t in window_inputs(rng, 1, 4, 5, 2, 3, 3))
    torch.library.opcheck(torch.ops.aau_kernels.window_attention_cpp_fwd.default, (q, k, v, table, 3, 1, 0.5))
    q, k, v, pq, pk = (t.requires_grad_(True) for t in row_inputs(rng, 2, 2, 5, 6, 3, 6))
    torch.library.opcheck(torch.ops.aau_kernels.row_attention_cpp_fwd.default, (q, k, v, pq, pk, 0.5, 4, "lower"))
    torch.library.opcheck(torch.ops.aau_kernels.row_logits_cpp_fwd.default, (q, k, pq, pk, 0.5, None, "upper"))
    scores = torch.randn(2, 4, 5, generator=rng, dtype=torch.float64, requires_grad=True)
    phi = torch.tensor(0.1, dtype=torch.float64, requires_grad=True)
    torch.library.opcheck(torch.ops.aau_kernels.sinkhorn_cpp_fwd.default, (scores, phi, 3))


def run_backward_with_threads(threads, fn):
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return fn()
    finally:
        torch.set_num_threads(previous)


@needs_ext
def test_outputs_and_gradients_are_deterministic(rng):
    """Outputs and every gradient, the table and phi ones included: the same bits on every run
    and for any thread count (the other tests may run on one thread, under pytest-xdist)."""
    win = [t.float().requires_grad_(True) for t in window_inputs(rng, 2, 30, 33, 2, 4, 7)]
    row = [t.float().requires_grad_(True) for t in row_inputs(rng, 40, 2, 23, 23, 4, 23)]
    sink = [torch.randn(40, 17, 17, generator=rng, requires_grad=True), torch.tensor(0.1, requires_grad=True)]

    def table_grads():
        w = ak.window_attention(*win, window=7, shift=3, backend="cpp")
        r = ak.row_attention(*row, mask="lower", backend="cpp")
        s = ak.row_logits(row[0], row[1], row[3], row[4], mask="upper", backend="cpp")
        t = ak.sinkhorn(*sink, backend="cpp")
        outs = (w.sin().sum(), r.sin().sum(), s.masked_fill(torch.isinf(s), 0).sin().sum(), t.exp().sin().sum())
        return (w, r, s, t) + torch.autograd.grad(outs, win + row + sink)

    runs = [run_backward_with_threads(threads, table_grads) for threads in (1, 2, 2, 3)]
    for run in runs[1:]:
        for a, b in zip(runs[0], run):
            assert torch.equal(a, b)


def test_package_works_without_the_extension():
    """With aau_kernels._C unavailable: no cpp backend, auto serves CPU calls with torch."""
    code = textwrap.dedent(
        """
        import sys, warnings
        sys.modules["aau_kernels._C"] = None  # any import of it raises ModuleNotFoundError
        import torch
        import aau_kernels as ak
        assert "cpp" not in ak.available_backends(), ak.available_backends()
        q = torch.randn(1, 5, 6, 2, 4)
        table = torch.randn(25, 2)
        out = ak.window_attention(q, q, q, table, window=3, shift=1)
        assert torch.equal(out, ak.window_attention(q, q, q, table, window=3, shift=1, backend="torch"))
        s = torch.randn(2, 4, 4)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            plan = ak.sinkhorn(s, torch.tensor(0.0), backend="cpp")
        assert any("not installed or not built" in str(w.message) for w in caught)
        assert torch.equal(plan, ak.sinkhorn(s, torch.tensor(0.0), backend="torch"))
        r = torch.randn(3, 2, 5, 4)
        p = torch.randn(2, 9, 4)
        assert ak.row_attention(r, r, r, p, p).shape == r.shape
        assert ak.row_logits(r, r, p, p, mask="lower").shape == (3, 5, 5)
        print("ok")
        """
    )
    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))
    result = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-2000:]
