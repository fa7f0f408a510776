"""The definition of ``linear``: the layer norm's reference, then ``F.linear``, then the residual add."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ..layer_norm import reference as layer_norm_reference


def linear(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor], norm_weight: Optional[torch.Tensor],
           norm_bias: Optional[torch.Tensor], residual: Optional[torch.Tensor], *, eps: float) -> torch.Tensor:
    if norm_weight is not None:
        x = layer_norm_reference.layer_norm(x, norm_weight, norm_bias, eps=eps, out_dtype=weight.dtype)
    with torch.autocast(x.device.type, enabled=False):  # the caller cast the weights: the product's dtype
        out = F.linear(x, weight, bias)
    return out if residual is None else residual + out
