"""The definitions of ``layer_norm`` (torch's own, at float32; float64 for float64 inputs) and of
``add_layer_norm`` (torch's add, then that layer norm of the rounded sum)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..checks import compute_dtype


def layer_norm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, *, eps: float,
               out_dtype: torch.dtype) -> torch.Tensor:
    dt = compute_dtype(x.dtype)
    return F.layer_norm(x.to(dt), (x.shape[-1],), weight.to(dt), bias.to(dt), eps).to(out_dtype)


def add_layer_norm(x: torch.Tensor, residual: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, *,
                   eps: float, out_dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    total = x + residual
    return total, layer_norm(total, weight, bias, eps=eps, out_dtype=out_dtype)
