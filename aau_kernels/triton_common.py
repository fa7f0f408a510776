"""What the three Triton backends share: the interpreter switch and the launch device."""
from __future__ import annotations

import contextlib
import os

import torch


def interpreting() -> bool:
    """Whether kernels run in Triton's CPU interpreter. Read from the environment as Triton
    does (not through ``triton.knobs``, which torch.compile cannot trace)."""
    return os.environ.get("TRITON_INTERPRET", "0").lower() in ("1", "true", "on")


def on_device_of(t: torch.Tensor):
    """Triton launches on the current CUDA device, not on the tensors' one: make it t's."""
    return torch.cuda.device(t.device) if t.device.type == "cuda" else contextlib.nullcontext()
