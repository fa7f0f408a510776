"""row_attention and row_logits (torch backend) against an explicit per-pair loop."""
import pytest
import torch

import aau_kernels as ak

from .naive import naive_logits, naive_row_attention


def inputs(rng, r, heads, wq, wk, d, p, dtype=torch.float64):
    q = torch.randn(r, heads, wq, d, generator=rng, dtype=dtype)
    k, v = (torch.randn(r, heads, wk, d, generator=rng, dtype=dtype) for _ in range(2))
    pq, pk = (torch.randn(heads, 2 * p - 1, d, generator=rng, dtype=dtype) for _ in range(2))
    return q, k, v, pq, pk


CASES = [  # r, heads, wq, wk, d, P, kv_len, mask
    (3, 2, 7, 7, 4, 7, None, None),
    (2, 3, 9, 9, 3, 9, 6, "lower"),
    (2, 1, 5, 8, 2, 11, None, "upper"),  # Wq != Wk, P > W
    (1, 2, 8, 8, 5, 8, 5, "upper"),  # queries i >= kv_len have no key
    (2, 2, 6, 4, 3, 6, 3, None),
]


@pytest.mark.parametrize("case", CASES)
def test_row_attention_matches_naive(rng, case):
    r, heads, wq, wk, d, p, kv_len, mask = case
    q, k, v, pq, pk = inputs(rng, r, heads, wq, wk, d, p)
    out = ak.row_attention(q, k, v, pq, pk, kv_len=kv_len, mask=mask, backend="torch")
    ref = naive_row_attention(q, k, v, pq, pk, d**-0.5, kv_len, mask)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("case", CASES)
def test_row_logits_matches_naive(rng, case):
    r, heads, wq, wk, d, p, kv_len, mask = case
    q, k, _, pq, pk = inputs(rng, r, heads, wq, wk, d, p)
    out = ak.row_logits(q, k, pq, pk, scale=0.7, kv_len=kv_len, mask=mask, backend="torch")
    logits, keep = naive_logits(q, k, pq, pk, 0.7, kv_len, mask)
    ref = logits.sum(1).masked_fill(~keep, float("-inf"))
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


def test_position_terms_read_opposite_offsets(rng):
    """With k = 0 only q·pk[j−i] survives; with q = 0 only pq[i−j]·k: check one entry each."""
    q, k, _, pq, pk = inputs(rng, 1, 1, 4, 4, 2, 4)
    only_pk = ak.row_logits(q, torch.zeros_like(k), pq, pk, scale=1.0)
    assert torch.allclose(only_pk[0, 1, 3], q[0, 0, 1] @ pk[0, 3 - 1 + 3])
    only_pq = ak.row_logits(torch.zeros_like(q), k, pq, pk, scale=1.0)
    assert torch.allclose(only_pq[0, 1, 3], pq[0, 1 - 3 + 3] @ k[0, 0, 3])


def test_non_contiguous_views(rng):
    x = torch.randn(2, 3, 6, 3, 2, 4, generator=rng, dtype=torch.float64)  # [N, H, W, 3, heads, d]
    q, k, v = (t.flatten(0, 1).transpose(1, 2) for t in x.unbind(dim=3))
    assert not q.is_contiguous()
    pq, pk = (torch.randn(2, 11, 4, generator=rng, dtype=torch.float64) for _ in range(2))
    out = ak.row_attention(q, k, v, pq, pk)
    ref = naive_row_attention(q.contiguous(), k.contiguous(), v.contiguous(), pq, pk, 0.5, None, None)
    torch.testing.assert_close(out, ref)


@pytest.mark.parametrize("kv_len,mask", [(None, None), (4, "lower"), (3, "upper")])
def test_gradcheck(rng, kv_len, mask):
    tensors = [t.requires_grad_(True) for t in inputs(rng, 2, 2, 5, 5, 2, 6)]
    assert torch.autograd.gradcheck(
        lambda *a: ak.row_attention(*a, kv_len=kv_len, mask=mask, backend="torch"), tuple(tensors)
    )
    q, k, _, pq, pk = tensors

    def logits(*a):
        out = ak.row_logits(*a, kv_len=kv_len, mask=mask, backend="torch")
        return out.masked_fill(torch.isinf(out), 0.0)

    assert torch.autograd.gradcheck(logits, (q, k, pq, pk))


def test_empty_rows_have_zero_output_and_gradient(rng):
    q, k, v, pq, pk = (t.requires_grad_(True) for t in inputs(rng, 1, 1, 6, 6, 3, 6))
    out = ak.row_attention(q, k, v, pq, pk, kv_len=4, mask="upper")
    assert torch.all(out[:, :, 4:] == 0)
    out.sum().backward()
    assert all(torch.isfinite(t.grad).all() for t in (q, k, v, pq, pk))
    assert torch.all(q.grad[:, :, 4:] == 0)


def test_bad_arguments():
    q = torch.randn(2, 3, 5, 4)
    tab = torch.randn(3, 9, 4)
    with pytest.raises(ValueError, match=r"P >= max\(Wq, Wk\) = 6"):
        ak.row_attention(q, torch.randn(2, 3, 6, 4), torch.randn(2, 3, 6, 4), tab, tab)
    with pytest.raises(ValueError, match="mask must be one of"):
        ak.row_attention(q, q, q, tab, tab, mask="triu")
    with pytest.raises(ValueError, match="kv_len must be <= Wk = 5"):
        ak.row_logits(q, q, tab, tab, kv_len=7)
    with pytest.raises(TypeError, match="kv_len must be an int"):
        ak.row_logits(q, q, tab, tab, kv_len=2.0)
    with pytest.raises(ValueError, match="must agree in R, heads and d"):
        ak.row_logits(q, torch.randn(2, 2, 5, 4), tab, tab)
    with pytest.raises(TypeError, match="dtype"):
        ak.row_logits(q, q.half(), tab, tab)


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_row_logits_into_a_strided_out(rng, backend):
    """out= writes exactly the [R, Wq, Wk] view (here the corner of a larger buffer, as the
    model's Sinkhorn plan), leaving the rest untouched."""
    if backend not in ak.available_backends():
        pytest.skip("the C++ extension is not built")
    q, k, _, pq, pk = inputs(rng, 2, 2, 6, 7, 3, 8)
    buffer = torch.full((2, 7, 8), float("nan"), dtype=torch.float64)
    with torch.no_grad():
        out = ak.row_logits(q, k, pq, pk, kv_len=5, mask="lower", out=buffer[:, :6, :7], backend=backend)
    assert out.data_ptr() == buffer.data_ptr()
    expected = ak.row_logits(q, k, pq, pk, kv_len=5, mask="lower", backend="torch")
    torch.testing.assert_close(buffer[:, :6, :7], expected)
    assert torch.isnan(buffer[:, 6]).all() and torch.isnan(buffer[:, :, 7]).all()


def test_row_logits_out_bad_arguments():
    q = torch.randn(2, 3, 5, 4)
    tab = torch.randn(3, 9, 4)
    with pytest.raises(ValueError, match=r"out must have shape \[R, Wq, Wk\] = \[2, 5, 5\]"):
        ak.row_logits(q, q, tab, tab, out=torch.empty(2, 5, 6))
    with pytest.raises(TypeError, match="out must have dtype torch.float32"):
        ak.row_logits(q.half(), q.half(), tab.half(), tab.half(), out=torch.empty(2, 5, 5, dtype=torch.half))
    with pytest.raises(RuntimeError, match="records no gradient"):
        ak.row_logits(q.requires_grad_(True), q, tab, tab, out=torch.empty(2, 5, 5))


def test_row_logits_out_refuses_memory_shared_with_inputs(rng):
    q, k, _, pq, pk = inputs(rng, 2, 1, 5, 5, 5, 5, dtype=torch.float32)
    with torch.no_grad():
        with pytest.raises(ValueError, match="out shares memory with q"):
            ak.row_logits(q, k, pq, pk, out=q[:, 0])
        with pytest.raises(ValueError, match="overlapping elements"):
            ak.row_logits(q, k, pq, pk, out=torch.zeros(1, 5, 5).expand(2, 5, 5))


@pytest.mark.parametrize("backend", ["torch", "cpp", "triton"])
def test_row_logits_out_bumps_the_version_counter(rng, backend):
    if backend not in ak.available_backends():
        pytest.skip(f"the {backend} backend is not available")
    q, k, _, pq, pk = inputs(rng, 2, 1, 5, 5, 16, 5, dtype=torch.float32)
    x = torch.randn(3, requires_grad=True)
    out = torch.randn(2, 5, 5)
    y = (out * x.sum()).sum()  # saves out
    with torch.no_grad():
        ak.row_logits(q, k, pq, pk, out=out, backend=backend)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        y.backward()
