"""window_attention (torch backend) against independent formulations."""
import itertools

import pytest
import torch

import aau_kernels as ak


def naive_window_attention(q, k, v, table, window, shift, scale):
    """Explicit loop over every valid query: find its window in the rolled padded grid, then
    loop over that window's tokens (SPEC §1.1 read literally)."""
    b, h, w, heads, d = q.shape
    m = window
    hp, wp = -(-h // m) * m, -(-w // m) * m
    shifted = shift > 0 and (hp > m or wp > m)
    sigma = shift if shifted else 0

    def part(pos, n):
        if pos < n - m:
            return 0
        return 1 if pos < n - sigma else 2

    def label(py, px):
        return part(py, hp) * 3 + part(px, wp) if shifted else 0

    out = torch.zeros_like(q)
    for bi, y, x in itertools.product(range(b), range(h), range(w)):
        py, px = (y - sigma) % hp, (x - sigma) % wp  # position after torch.roll(-sigma)
        wy, wx = py // m, px // m
        ya, xa = py % m, px % m
        logits, values = [], []
        for yb, xb in itertools.product(range(m), range(m)):
            ry, rx = wy * m + yb, wx * m + xb
            oy, ox = (ry + sigma) % hp, (rx + sigma) % wp  # original coordinates of the key
            if oy >= h or ox >= w or label(ry, rx) != label(py, px):
                continue
            bias = table[(ya - yb + m - 1) * (2 * m - 1) + (xa - xb + m - 1)]
            logits.append(scale * (q[bi, y, x] * k[bi, oy, ox]).sum(-1) + bias)
            values.append(v[bi, oy, ox])
        p = torch.softmax(torch.stack(logits), dim=0)  # [keys, heads]
        out[bi, y, x] = (p[..., None] * torch.stack(values)).sum(0)
    return out


def swin_window_attention(q, k, v, table, window, shift, scale):
    """The classic Swin code path: roll, partition, gathered bias, -100 region mask."""
    b, h, w, heads, d = q.shape
    m = window
    n = m * m
    coords = torch.stack(torch.meshgrid(torch.arange(m), torch.arange(m), indexing="ij")).flatten(1)
    rel = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + (m - 1)
    index = rel[..., 0] * (2 * m - 1) + rel[..., 1]
    if shift:
        q, k, v = (torch.roll(t, (-shift, -shift), (1, 2)) for t in (q, k, v))

    def partition(t):
        return t.view(b, h // m, m, w // m, m, heads, d).permute(0, 1, 3, 5, 2, 4, 6).reshape(-1, heads, n, d)

    attn = scale * partition(q) @ partition(k).transpose(-1, -2) + table[index].permute(2, 0, 1)
    if shift:
        img = torch.zeros(h, w)
        count = 0
        for hs in (slice(0, -m), slice(-m, -shift), slice(-shift, None)):
            for ws in (slice(0, -m), slice(-m, -shift), slice(-shift, None)):
                img[hs, ws] = count
                count += 1
        lab = img.view(h // m, m, w // m, m).permute(0, 2, 1, 3).reshape(-1, n)
        mask = (lab[:, None, :] != lab[:, :, None]).to(q.dtype) * -100.0
        attn = attn.view(b, -1, heads, n, n) + mask[None, :, None]
        attn = attn.view(-1, heads, n, n)
    out = torch.softmax(attn, -1) @ partition(v)
    out = out.view(b, h // m, w // m, heads, m, m, d).permute(0, 1, 4, 2, 5, 3, 6).reshape(b, h, w, heads, d)
    if shift:
        out = torch.roll(out, (shift, shift), (1, 2))
    return out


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


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_low_precision_inputs_keep_dtype(rng, dtype):
    q, k, v, table = inputs(rng, 1, 6, 6, 2, 4, 3, dtype=torch.float64)
    out = ak.window_attention(*(t.to(dtype) for t in (q, k, v)), table.float(), window=3, shift=1)
    assert out.dtype == dtype
    ref = ak.window_attention(q, k, v, table, window=3, shift=1)
    torch.testing.assert_close(out.double(), ref, rtol=2e-2, atol=2e-2)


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
