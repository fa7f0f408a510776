"""Epipolar cross-attention between the left and right halves of a feature batch."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

import aau_kernels as ak

from .norm import LayerNorm, fused_linear, prologue


def sinusoidal_table(
    offsets: torch.Tensor, channels: int, temperature: float, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """[len, channels]: sin/cos of ``offsets`` (full-resolution pixels), interleaved per frequency."""
    freq = temperature ** (-torch.arange(0, channels, 2, dtype=dtype, device=offsets.device) / channels)
    angles = offsets.to(dtype)[:, None] * freq[None, :]
    return torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(1)


def _rows(x: torch.Tensor, parts: int, heads: int) -> list[torch.Tensor]:
    """[N, H, W, parts·C] -> ``parts`` tensors [N·H, heads, W, d]: views, unless N > 1 and the
    rows of x are a slice (then N and H do not merge without a copy)."""
    n, h, w, c = x.shape
    x = x.view(n, h, w, parts, heads, c // (parts * heads)).flatten(0, 1)
    return [t.transpose(1, 2) for t in x.unbind(dim=2)]


def _unrows(x: torch.Tensor, n: int) -> torch.Tensor:
    """[N·H, heads, W, d] -> [N, H, W, heads·d]."""
    r, heads, w, d = x.shape
    return x.transpose(1, 2).reshape(n, r // n, w, heads * d)


class CrossAttention(nn.Module):
    """Right attends to left, then left to the updated right, along image rows (paper eqs.).

    One LayerNorm, one qkv Linear and one output projection serve both directions. The
    position tables are the sinusoidal encoding of the relative offset in full-resolution
    pixels passed through the q and k parts of the qkv Linear; the right-query pass uses
    them reversed so that both passes see the same function of the disparity x_L − x_R.
    """

    def __init__(self, dim: int, heads: int, rpe: bool = True, temperature: float = 10000.0, backend=None):
        super().__init__()
        self.dim, self.heads, self.rpe, self.temperature, self.backend = dim, heads, rpe, temperature, backend
        self.norm = LayerNorm(dim, backend)  # runs in the q/kv products' prologue (_project)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def _project(self, x: torch.Tensor, part: slice, normed: bool = False) -> torch.Tensor:
        """The q, k, v parts ``part`` of the qkv Linear on x; ``normed``: on the norm of x, in
        the product's prologue."""
        c = self.dim
        bias = None if self.qkv.bias is None else self.qkv.bias[part.start * c : part.stop * c]
        weight = self.qkv.weight[part.start * c : part.stop * c]
        if not normed:
            return F.linear(x, weight, bias)
        return ak.linear(x, weight, bias, **prologue(self.norm), backend=self.backend)

    def position_tables(self, width: int, pixels_per_step: int, like: torch.Tensor):
        """pq, pk: [heads, 2·width−1, d]; row t is the low-res offset t − (width−1)."""
        d = self.dim // self.heads
        if not self.rpe:
            zeros = like.new_zeros(self.heads, 2 * width - 1, d)
            return zeros, zeros
        offsets = torch.arange(-(width - 1), width, device=like.device) * pixels_per_step
        weight_dtype = self.qkv.weight.dtype
        table = sinusoidal_table(offsets, self.dim, self.temperature, torch.promote_types(weight_dtype, torch.float32))
        table = table.to(weight_dtype)
        pq_pk = self._project(table, slice(0, 2)).view(2 * width - 1, 2, self.heads, d)
        return pq_pk[:, 0].transpose(0, 1), pq_pk[:, 1].transpose(0, 1)

    def _attend_right(self, x: torch.Tensor, pixels_per_step: int, kv_len: Optional[int]):
        """The right half's update r̂ (right queries on left keys), with the left half's qkv
        projection and the position tables, which the left pass reuses."""
        n, w = x.shape[0] // 2, x.shape[2]
        left_qkv = self._project(x[:n], slice(0, 3), normed=True)
        _, k_l, v_l = _rows(left_qkv, 3, self.heads)
        (q_r,) = _rows(self._project(x[n:], slice(0, 1), normed=True), 1, self.heads)
        pq, pk = self.position_tables(w, pixels_per_step, k_l)
        r_hat = ak.row_attention(q_r, k_l, v_l, pq.flip(1), pk.flip(1), kv_len=kv_len, backend=self.backend)
        return left_qkv, self.proj(_unrows(r_hat, n)), pq, pk

    def forward(self, x: torch.Tensor, pixels_per_step: int, kv_len: Optional[int]) -> torch.Tensor:
        """x: [2N, H, W, C], left images first; keys j >= kv_len are padding. Returns the updated x."""
        n = x.shape[0] // 2
        left_qkv, r_hat, pq, pk = self._attend_right(x, pixels_per_step, kv_len)
        (q_l,) = _rows(left_qkv[..., : self.dim], 1, self.heads)
        k_r, v_r = _rows(self._project(r_hat, slice(1, 3)), 2, self.heads)
        l_hat = ak.row_attention(q_l, k_r, v_r, pq, pk, kv_len=kv_len, backend=self.backend)
        left = fused_linear(self.proj, _unrows(l_hat, n), residual=x[:n], backend=self.backend)
        return torch.cat([left, x[n:] + r_hat], dim=0)

    def matching_scores(self, x: torch.Tensor, pixels_per_step: int, rows: int, cols: int,
                        out: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``row_logits(Q_L, K_R)`` (mask "lower") of the valid region, the first ``rows`` rows
        and ``cols`` columns of x (the rest is padding): [N·rows, cols, cols] float32, or
        written into ``out`` (no gradient then)."""
        left_qkv, r_hat, pq, pk = self._attend_right(x, pixels_per_step, cols)
        (q_l,) = _rows(left_qkv[:, :rows, :cols, : self.dim], 1, self.heads)
        (k_r,) = _rows(self._project(r_hat[:, :rows, :cols], slice(1, 2)), 1, self.heads)
        return ak.row_logits(q_l, k_r, pq, pk, mask="lower", out=out, backend=self.backend)
