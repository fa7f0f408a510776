"""What the three Triton backends share: the interpreter switch and the launch device."""
from __future__ import annotations

import contextlib

import torch
import triton


def interpreting() -> bool:
    """Whether kernels run in Triton's CPU interpreter (``TRITON_INTERPRET``, read as Triton reads it)."""
    return bool(triton.knobs.runtime.interpret)


def on_device_of(t: torch.Tensor):
    """Triton launches on the current CUDA device, not on the tensors' one: make it t's."""
    return torch.cuda.device(t.device) if t.device.type == "cuda" else contextlib.nullcontext()
