"""Swin window self-attention with relative-position bias (SPEC §1.1)."""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference

OP = "window_attention"
dispatch.register(OP, "torch", reference.window_attention)
dispatch.load_backends(__name__)


def window_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    table: torch.Tensor,
    *,
    window: int,
    shift: int = 0,
    scale: Optional[float] = None,
    backend: Optional[str] = None,
) -> torch.Tensor:
    """Attention inside M×M windows of an image-layout ``[B, H, W, heads, d]`` tensor.

    Pads to multiples of ``window``, rolls by ``-shift`` (0 or ``window // 2``) with Swin's
    region mask, adds ``table[(ya−yb+M−1)(2M−1) + (xa−xb+M−1), h]`` to the logits, and
    returns ``[B, H, W, heads, d]`` in q's dtype. ``table`` is ``[(2M−1)², heads]``.
    """
    checks.tensor("q", q, 5, "[B, H, W, heads, d]")
    checks.tensor("k", k, 5, "[B, H, W, heads, d]")
    checks.tensor("v", v, 5, "[B, H, W, heads, d]")
    checks.same_shape("q", q, "k", k)
    checks.same_shape("q", q, "v", v)
    checks.tensor("table", table, 2, "[(2*window-1)**2, heads]")
    checks.same_device_dtype({"q": q, "k": k, "v": v})
    if table.device != q.device:
        raise ValueError(f"table is on {table.device} but q is on {q.device}")
    window = checks.positive_int("window", window)
    if isinstance(shift, bool) or not isinstance(shift, int) or shift not in (0, window // 2):
        raise ValueError(f"shift must be 0 or window // 2 = {window // 2}, got {shift!r}")
    heads = q.shape[3]
    expected = ((2 * window - 1) ** 2, heads)
    if tuple(table.shape) != expected:
        raise ValueError(
            f"table must have shape [(2*window-1)**2, heads] = {list(expected)} for window={window} "
            f"and q of shape {tuple(q.shape)}, got {tuple(table.shape)}"
        )
    scale = checks.scale(scale, q.shape[4])
    args, kwargs = (q, k, v, table), dict(window=window, shift=shift, scale=scale)
    return dispatch.resolve(OP, backend, q.device, args, kwargs)(*args, **kwargs)
