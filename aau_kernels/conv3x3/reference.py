"""The definition of ``conv3x3``: torch's convolution in x's dtype (on ``cat([lead, x])`` where
there are lead channels), then the ReLU or the residual add."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F


def with_lead(x: torch.Tensor, lead: Optional[torch.Tensor]) -> torch.Tensor:
    """``cat([lead, x], 1)`` in x's memory layout (cat keeps channels-last only where its first
    input has it as its own), or x without lead channels."""
    if lead is None:
        return x
    layout = torch.channels_last if x.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
    return torch.cat([lead, x], 1).contiguous(memory_format=layout)


def conv3x3(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor], residual: Optional[torch.Tensor],
            lead: Optional[torch.Tensor], *, relu: bool) -> torch.Tensor:
    x = with_lead(x, lead)
    with torch.autocast(x.device.type, enabled=False):
        out = F.conv2d(x, weight.to(x.dtype), None if bias is None else bias.to(x.dtype), padding=1)
    if relu:
        out = out.relu() if out.requires_grad else out.relu_()
    return out if residual is None else residual + out
