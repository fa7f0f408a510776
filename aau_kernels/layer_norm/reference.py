"""The definition of ``layer_norm``: torch's own, at float32 (float64 for float64 inputs)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..checks import compute_dtype


def layer_norm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, *, eps: float,
               out_dtype: torch.dtype) -> torch.Tensor:
    dt = compute_dtype(x.dtype)
    return F.layer_norm(x.to(dt), (x.shape[-1],), weight.to(dt), bias.to(dt), eps).to(out_dtype)
