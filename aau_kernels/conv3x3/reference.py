"""The definition of ``conv3x3``: torch's convolution in x's dtype (on ``cat([lead, x])`` where
there are lead channels), then the ReLU or the residual add."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F


def conv3x3(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor], residual: Optional[torch.Tensor],
            lead: Optional[torch.Tensor], *, relu: bool) -> torch.Tensor:
    if lead is not None:  # (cat keeps channels-last only where its first input has it as its own)
        layout = torch.channels_last if x.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
        x = torch.cat([lead, x], 1).contiguous(memory_format=layout)
    with torch.autocast(x.device.type, enabled=False):
        out = F.conv2d(x, weight.to(x.dtype), None if bias is None else bias.to(x.dtype), padding=1)
    if relu:
        out = out.relu() if out.requires_grad else out.relu_()
    return out if residual is None else residual + out
