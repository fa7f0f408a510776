"""Pure-PyTorch row attention and matching scores: the definition of SPEC §1.2.

Builds the full ``[R, heads, Wq, Wk]`` logits with the data–position and position–data
terms gathered from the ``[heads, 2P−1, d]`` tables (row t is offset t − (P−1)).
"""
from __future__ import annotations

from typing import Optional

import torch

from ..checks import compute_dtype


def key_mask(wq: int, wk: int, kv_len: Optional[int], mask: Optional[str], device=None) -> torch.Tensor:
    """[Wq, Wk] bool: True where key j may be attended by query i."""
    i = torch.arange(wq, device=device)[:, None]
    j = torch.arange(wk, device=device)[None, :]
    keep = torch.ones(wq, wk, dtype=torch.bool, device=device)
    if kv_len is not None:
        keep = keep & (j < kv_len)
    if mask == "lower":
        keep = keep & (j <= i)
    elif mask == "upper":
        keep = keep & (j >= i)
    return keep


def logits(q, k, pq, pk, scale: float) -> torch.Tensor:
    """scale · (q_i·k_j + q_i·pk[j−i] + pq[i−j]·k_j), shape [R, heads, Wq, Wk]."""
    wq, wk = q.shape[2], k.shape[2]
    p = (pq.shape[1] + 1) // 2
    i = torch.arange(wq, device=q.device)[:, None]
    j = torch.arange(wk, device=q.device)[None, :]
    pk_rel = pk[:, j - i + p - 1]  # [heads, Wq, Wk, d]
    pq_rel = pq[:, i - j + p - 1]
    data = torch.einsum("rhid,rhjd->rhij", q, k)
    data_pos = torch.einsum("rhid,hijd->rhij", q, pk_rel)
    pos_data = torch.einsum("hijd,rhjd->rhij", pq_rel, k)
    return scale * (data + data_pos + pos_data)


def row_attention(q, k, v, pq, pk, *, scale: float, kv_len: Optional[int], mask: Optional[str]) -> torch.Tensor:
    out_dtype = q.dtype
    dt = compute_dtype(q.dtype)
    q, k, v, pq, pk = (t.to(dt) for t in (q, k, v, pq, pk))
    a = logits(q, k, pq, pk, scale)
    keep = key_mask(q.shape[2], k.shape[2], kv_len, mask, q.device)
    # Queries with no key at all (only possible with mask="upper" and i >= kv_len) output 0.
    has_key = keep.any(dim=1, keepdim=True)
    a = a.masked_fill(~keep, float("-inf")).masked_fill(~has_key, 0.0)
    p = torch.softmax(a, dim=-1) * has_key
    return (p @ v).to(out_dtype)


def row_logits(q, k, pq, pk, *, scale: float, kv_len: Optional[int], mask: Optional[str]) -> torch.Tensor:
    dt = compute_dtype(q.dtype)
    q, k, pq, pk = (t.to(dt) for t in (q, k, pq, pk))
    a = logits(q, k, pq, pk, scale).sum(dim=1)
    keep = key_mask(q.shape[2], k.shape[2], kv_len, mask, q.device)
    return a.masked_fill(~keep, float("-inf"))


def copying_out(impl):
    """``row_logits`` with ``out`` from an out-of-place ``impl``: computed, then copied into ``out``."""

    def row_logits_out(q, k, pq, pk, out, *, scale: float, kv_len: Optional[int], mask: Optional[str]) -> torch.Tensor:
        return out.copy_(impl(q, k, pq, pk, scale=scale, kv_len=kv_len, mask=mask))

    return row_logits_out
