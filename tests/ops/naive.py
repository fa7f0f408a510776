"""Independent formulations of the three ops, written for clarity, not speed.

Every backend's tests compare against these (float64 inputs).
"""
import itertools
import math

import numpy as np
import torch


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


def naive_logits(q, k, pq, pk, scale, kv_len, mask):
    """[R, heads, Wq, Wk] logits and keep-mask, one (i, j) pair at a time."""
    r, heads, wq, d = q.shape
    wk = k.shape[2]
    p = (pq.shape[1] + 1) // 2
    logits = torch.empty(r, heads, wq, wk, dtype=q.dtype)
    keep = torch.zeros(wq, wk, dtype=torch.bool)
    for i in range(wq):
        for j in range(wk):
            data = (q[:, :, i] * k[:, :, j]).sum(-1)
            data_pos = (q[:, :, i] * pk[:, j - i + p - 1]).sum(-1)
            pos_data = (pq[:, i - j + p - 1] * k[:, :, j]).sum(-1)
            logits[:, :, i, j] = scale * (data + data_pos + pos_data)
            keep[i, j] = (kv_len is None or j < kv_len) and (
                mask is None or (mask == "lower" and j <= i) or (mask == "upper" and j >= i)
            )
    return logits, keep


def naive_row_attention(q, k, v, pq, pk, scale, kv_len, mask):
    logits, keep = naive_logits(q, k, pq, pk, scale, kv_len, mask)
    out = torch.zeros(q.shape[:3] + (v.shape[3],), dtype=q.dtype)
    for i in range(q.shape[2]):
        cols = keep[i].nonzero()[:, 0]
        if len(cols):
            p = torch.softmax(logits[:, :, i, cols], dim=-1)
            out[:, :, i] = (p[..., None] * v[:, :, cols]).sum(2)
    return out


def lse(a, axis):
    top = np.max(a, axis=axis, keepdims=True)
    return np.squeeze(top, axis) + np.log(np.sum(np.exp(a - top), axis=axis))


def naive_sinkhorn(scores, phi, iters):
    """One row at a time, Z and the marginals written out by hand."""
    out = []
    for s in np.asarray(scores, dtype=np.float64):
        n, m = s.shape
        z = np.full((n + 1, m + 1), float(phi))
        z[:n, :m] = s
        mu = np.array([1.0 / (n + m)] * n + [m / (n + m)])
        nu = np.array([1.0 / (n + m)] * m + [n / (n + m)])
        u, v = np.zeros(n + 1), np.zeros(m + 1)
        for _ in range(iters):
            v = np.log(nu) - lse(z + u[:, None], axis=0)
            u = np.log(mu) - lse(z + v[None, :], axis=1)
        out.append(z + u[:, None] + v[None, :] + math.log(n + m))
    return torch.from_numpy(np.stack(out))
