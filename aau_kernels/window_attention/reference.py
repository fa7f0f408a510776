"""Pure-PyTorch window attention: the definition of SPEC §1.1, step by step.

It builds the padded, rolled, partitioned tensors and the region mask that the fused
backends avoid. Computes in float32 (float64 for float64 inputs) and returns q's dtype.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..checks import compute_dtype


def relative_position_index(window: int, device=None) -> torch.Tensor:
    """[M², M²] index into the [(2M−1)², heads] table for tokens a, b of one window."""
    n = torch.arange(window * window, device=device)
    ys, xs = n // window, n % window
    dy = ys[:, None] - ys[None, :] + window - 1
    dx = xs[:, None] - xs[None, :] + window - 1
    return dy * (2 * window - 1) + dx


def region_labels(hp: int, wp: int, window: int, shift: int, device=None) -> torch.Tensor:
    """Swin's shifted-window region label of every position of the rolled, padded grid."""

    def part(n: int) -> torch.Tensor:
        pos = torch.arange(n, device=device)
        return (pos >= n - window).long() + (pos >= n - shift).long()

    return part(hp)[:, None] * 3 + part(wp)[None, :]


def _partition(t: torch.Tensor, window: int) -> torch.Tensor:
    """[B, Hp, Wp, ...] -> [B, Hp/M, Wp/M, M², ...] (row-major tokens inside a window)."""
    b, hp, wp = t.shape[:3]
    rest = t.shape[3:]
    t = t.reshape(b, hp // window, window, wp // window, window, *rest)
    t = t.permute(0, 1, 3, 2, 4, *range(5, t.dim()))
    return t.reshape(b, hp // window, wp // window, window * window, *rest)


def _unpartition(t: torch.Tensor, window: int) -> torch.Tensor:
    b, nh, nw = t.shape[:3]
    rest = t.shape[4:]
    t = t.reshape(b, nh, nw, window, window, *rest)
    t = t.permute(0, 1, 3, 2, 4, *range(5, t.dim()))
    return t.reshape(b, nh * window, nw * window, *rest)


def window_attention(q, k, v, table, *, window: int, shift: int, scale: float) -> torch.Tensor:
    out_dtype = q.dtype
    dt = compute_dtype(q.dtype)
    q, k, v, table = (t.to(dt) for t in (q, k, v, table))
    b, h, w, heads, d = q.shape
    m = window
    hp, wp = -(-h // m) * m, -(-w // m) * m

    # 1. pad bottom/right; padded tokens are not valid keys
    pad = (0, 0, 0, 0, 0, wp - w, 0, hp - h)
    q, k, v = (F.pad(t, pad) for t in (q, k, v))
    valid = torch.zeros(1, hp, wp, dtype=torch.bool, device=q.device)
    valid[:, :h, :w] = True

    # 2. cyclic shift, region labels on the rolled grid
    shifted = shift > 0 and (hp > m or wp > m)
    if shifted:
        q, k, v, valid = (torch.roll(t, shifts=(-shift, -shift), dims=(1, 2)) for t in (q, k, v, valid))

    # 3. partition and logits: [B, nH, nW, heads, M², M²]
    qw, kw, vw = (_partition(t, m).transpose(3, 4) for t in (q, k, v))
    logits = scale * qw @ kw.transpose(-1, -2)
    bias = table[relative_position_index(m, q.device)]  # [M², M², heads]
    logits = logits + bias.permute(2, 0, 1)

    key_valid = _partition(valid, m)[0]  # [nH, nW, M²]
    allowed = key_valid[..., None, :].expand(-1, -1, m * m, -1)
    if shifted:
        labels = _partition(region_labels(hp, wp, m, shift, q.device)[None], m)[0]
        allowed = allowed & (labels[..., :, None] == labels[..., None, :])
    # Padded queries (cropped below) see their whole window, so no row is empty.
    allowed = allowed | ~key_valid[..., :, None]
    logits = logits.masked_fill(~allowed[None, :, :, None], float("-inf"))

    # 4. softmax, weighted sum, reverse partition and shift, crop
    out = torch.softmax(logits, dim=-1) @ vw  # [B, nH, nW, heads, M², d]
    out = _unpartition(out.transpose(3, 4), m)
    if shifted:
        out = torch.roll(out, shifts=(shift, shift), dims=(1, 2))
    return out[:, :h, :w].to(out_dtype)
