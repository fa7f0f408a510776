"""What the Triton backends share: the interpreter switch, the launch device, the eager launch rule."""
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


PLAIN_TENSORS = (torch.Tensor, torch.nn.Parameter)


def direct_launch(*tensors: torch.Tensor) -> bool:
    """Whether a call may launch its kernels directly rather than through its torch.library op:
    eager, on plain tensors, with no gradient to record. The op's dispatch wrapper costs about
    as much host time as the launch itself, and the model makes ~85 such calls per forward;
    torch.compile and export, autograd and tensor subclasses (tracing's fake tensors) need it."""
    if torch.compiler.is_compiling():
        return False
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    return all(type(t) in PLAIN_TENSORS for t in tensors)
