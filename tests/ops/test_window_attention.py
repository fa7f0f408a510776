"""window_attention (torch backend) against independent formulations."""
import pytest
import torch

import aau_kernels as ak

from .naive import naive_window_attention, swin_window_attention


def inputs(rng, b, h, w, heads, d, m, dtype=torch.float64):
    q, k, v = (torch.randn(b, h, w, heads, d, generator=rng, dtype=dtype) for _ in range(3))
    table = torch.randn((2 * m - 1) ** 2, heads, generator=rng, dtype=dtype)
    return q, k, v, table


CASES = [  # b, h, w, heads, d, window
    (1, 5, 7, 2, 3, 3),  # not multiples of M
    (2, 9, 6, 3, 4, 4),  # batch > 1, one side a multiple
    (1, 3, 11, 1, 5, 4),  # H smaller than M
    (1, 2, 2, 2, 3, 3),  # H and W smaller than M
    (2, 7, 7, 2, 2, 7),  # exactly one window
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("shifted", [False, True])
def test_matches_naive_loop(rng, case, shifted):
    b, h, w, heads, d, m = case
    q, k, v, table = inputs(rng, b, h, w, heads, d, m)
    shift = m // 2 if shifted else 0
    out = ak.window_attention(q, k, v, table, window=m, shift=shift, backend="torch")
    ref = naive_window_attention(q, k, v, table, m, shift, d**-0.5)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("h,w,m", [(6, 9, 3), (8, 8, 4), (14, 7, 7)])
@pytest.mark.parametrize("shifted", [False, True])
def test_matches_classic_swin(rng, h, w, m, shifted):
    q, k, v, table = inputs(rng, 2, h, w, 3, 4, m)
    shift = m // 2 if shifted else 0
    out = ak.window_attention(q, k, v, table, window=m, shift=shift, scale=0.3, backend="torch")
    ref = swin_window_attention(q, k, v, table, m, shift, 0.3)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


def test_non_contiguous_packed_qkv(rng):
    qkv = torch.randn(2, 5, 6, 3, 2, 4, generator=rng, dtype=torch.float64)
    q, k, v = qkv.unbind(dim=3)
    table = torch.randn(25, 2, generator=rng, dtype=torch.float64)
    out = ak.window_attention(q, k, v, table, window=3, shift=1)
    ref = naive_window_attention(q.contiguous(), k.contiguous(), v.contiguous(), table, 3, 1, 0.5)
    torch.testing.assert_close(out, ref)


@pytest.mark.parametrize("shift", [0, 1])
def test_gradcheck(rng, shift):
    q, k, v, table = inputs(rng, 1, 4, 5, 2, 2, 3)
    for t in (q, k, v, table):
        t.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda *a: ak.window_attention(*a, window=3, shift=shift, backend="torch"), (q, k, v, table)
    )


@pytest.mark.parametrize("dtype, tol", [(torch.float16, 2e-2), (torch.bfloat16, 2e-2), (torch.float32, 1e-5)])
def test_low_precision_inputs_keep_dtype(rng, dtype, tol):
    q, k, v, table = inputs(rng, 1, 6, 6, 2, 4, 3, dtype=torch.float64)
    out = ak.window_attention(*(t.to(dtype) for t in (q, k, v)), table.float(), window=3, shift=1)
    assert out.dtype == dtype
    ref = ak.window_attention(q, k, v, table, window=3, shift=1)
    torch.testing.assert_close(out.double(), ref, rtol=tol, atol=tol)


def test_bad_arguments():
    q = torch.randn(1, 4, 4, 2, 8)
    table = torch.randn(49, 2)
    with pytest.raises(ValueError, match="shift must be 0 or window // 2 = 3"):
        ak.window_attention(q, q, q, table, window=7, shift=2)
    with pytest.raises(ValueError, match=r"table must have shape .*\[169, 2\]"):
        ak.window_attention(q, q, q, table, window=7)
    with pytest.raises(ValueError, match="q and k must have the same shape"):
        ak.window_attention(q, q[:, :3], q, table, window=4)
    with pytest.raises(ValueError, match=r"q must have shape \[B, H, W, heads, d\]"):
        ak.window_attention(q[0], q[0], q[0], table, window=4)
    with pytest.raises(TypeError, match="floating dtype"):
        ak.window_attention(q.long(), q.long(), q.long(), table, window=4)
    with pytest.raises(ValueError, match="backend must be one of"):
        ak.window_attention(q, q, q, table, window=4, backend="cuda")
