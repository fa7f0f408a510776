"""LayerNorm through ``aau_kernels.layer_norm`` and ``add_layer_norm`` (one fused kernel per call on
the triton backend)."""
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

    def add(self, x: torch.Tensor, residual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x + residual, self(x + residual))`` in one fused kernel on the triton backend."""
        return ak.add_layer_norm(x, residual, self.weight, self.bias, eps=self.eps, out_dtype=self._out_dtype(x),
                                 backend=self.backend)

    def _out_dtype(self, x: torch.Tensor) -> Optional[torch.dtype]:
        device = x.device.type
        return torch.get_autocast_dtype(device) if self.to_autocast and torch.is_autocast_enabled(device) else None
