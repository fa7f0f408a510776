"""LayerNorm through ``aau_kernels.layer_norm`` (one kernel per call on the triton backend), and
:func:`fused_linear`: a Linear with the norm before it and the residual add after it in one
``aau_kernels.linear`` call."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn

import aau_kernels as ak


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm(dim)`` with the same parameters and state dict, on the model's backend.

    ``to_autocast``: under autocast the output comes in the autocast dtype — for a layer whose
    next op is a Linear, which would cast it to that dtype anyway (the same numbers, one
    conversion kernel fewer). Otherwise the output dtype is what CUDA autocast's layer norm gives
    (float32 for half inputs; under CPU autocast too, where torch's would keep the input dtype).
    """

    def __init__(self, dim: int, backend: Optional[str] = None, to_autocast: bool = False):
        super().__init__(dim)
        self.backend, self.to_autocast = backend, to_autocast

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ak.layer_norm(x, self.weight, self.bias, eps=self.eps, out_dtype=self._out_dtype(x),
                             backend=self.backend)

    def _out_dtype(self, x: torch.Tensor) -> Optional[torch.dtype]:
        device = x.device.type
        return torch.get_autocast_dtype(device) if self.to_autocast and torch.is_autocast_enabled(device) else None


def prologue(norm: Optional[LayerNorm]) -> dict:
    """The keyword arguments that give ``norm`` to a fused product's prologue (``ak.linear``,
    ``ak.mlp``): its output in the product's dtype, as ``LayerNorm(to_autocast=True)`` gives it."""
    return {} if norm is None else dict(norm_weight=norm.weight, norm_bias=norm.bias, eps=norm.eps)


def fused_linear(layer: nn.Linear, x: torch.Tensor, norm: Optional[LayerNorm] = None,
                 residual: Optional[torch.Tensor] = None, backend: Optional[str] = None) -> torch.Tensor:
    """``residual + layer(norm(x))`` (without ``norm``: of x; without ``residual``: no add)."""
    return ak.linear(x, layer.weight, layer.bias, **prologue(norm), residual=residual, backend=backend)
