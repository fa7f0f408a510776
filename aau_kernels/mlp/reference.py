"""The definition of ``mlp``: the layer norm's reference (when asked), torch's Linear → GELU → Linear in
the product dtype, then the residual add.

The same operations, in the same order and dtypes, as ``residual + nn.Sequential(Linear, GELU,
Linear)(x)`` under the caller's autocast (the model's Swin blocks before the op existed), so that
the torch backend gives their numbers bit for bit.
"""
from __future__ import annotations

from functools import partial
from typing import Optional

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from ..layer_norm import reference as layer_norm_reference


def _cast(t: Optional[torch.Tensor], dtype: torch.dtype) -> Optional[torch.Tensor]:
    return None if t is None else t.to(dtype)


def _products(x, w1, b1, w2, b2, norm_weight, norm_bias, eps: float, dtype: torch.dtype) -> torch.Tensor:
    if norm_weight is not None:  # LayerNorm(to_autocast=True): its output in the product dtype
        x = layer_norm_reference.layer_norm(x, norm_weight, norm_bias, eps=eps, out_dtype=dtype)
    # The casts are autocast's own (a no-op for it when dtype is the autocast dtype).
    hidden = F.gelu(F.linear(x.to(dtype), w1.to(dtype), _cast(b1, dtype)))
    return F.linear(hidden, w2.to(dtype), _cast(b2, dtype))


def mlp(x: torch.Tensor, w1: torch.Tensor, b1: Optional[torch.Tensor], w2: torch.Tensor, b2: Optional[torch.Tensor],
        norm_weight: Optional[torch.Tensor], norm_bias: Optional[torch.Tensor], residual: Optional[torch.Tensor], *,
        eps: float, dtype: torch.dtype, recompute: bool) -> torch.Tensor:
    products = partial(_products, w1=w1, b1=b1, w2=w2, b2=b2, norm_weight=norm_weight, norm_bias=norm_bias, eps=eps,
                       dtype=dtype)
    if recompute and torch.is_grad_enabled():
        # Keep only x; the hidden runs again in the backward. The parameters ride in the closure,
        # not among the inputs the checkpoint saves: they live anyway, and saved they would count
        # as kept activations (tests/test_model.py counts saved storages).
        out = checkpoint(products, x, use_reentrant=False, preserve_rng_state=False)
    else:
        out = products(x)
    return out if residual is None else residual + out
