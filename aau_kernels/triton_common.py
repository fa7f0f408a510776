"""What the Triton backends share: the interpreter switch, the launch device, the eager entry."""
from __future__ import annotations

import contextlib
import os
from typing import Callable

import torch
from torch.autograd.function import once_differentiable


def interpreting() -> bool:
    """Whether kernels run in Triton's CPU interpreter. Read from the environment as Triton
    does (not through ``triton.knobs``, which torch.compile cannot trace)."""
    return os.environ.get("TRITON_INTERPRET", "0").lower() in ("1", "true", "on")


def on_device_of(t: torch.Tensor):
    """Triton launches on the current CUDA device, not on the tensors' one: make it t's."""
    return torch.cuda.device(t.device) if t.device.type == "cuda" else contextlib.nullcontext()


PLAIN_TENSORS = (torch.Tensor, torch.nn.Parameter)


def eager(*tensors: torch.Tensor) -> bool:
    """Whether a call may bypass its torch.library op: not traced (torch.compile, export) and on
    plain tensors (tracing's fake tensors and other subclasses need the op's dispatch). The op's
    dispatch wrapper costs more host time than the kernel launch behind it."""
    if torch.compiler.is_compiling():
        return False
    return all(type(t) in PLAIN_TENSORS for t in tensors)


def records_grad(*tensors: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def direct_launch(*tensors: torch.Tensor) -> bool:
    """Whether a call may launch its kernels with nothing around them: eager, on plain tensors,
    with no gradient to record."""
    return eager(*tensors) and not records_grad(*tensors)


class FusedOp:
    """A kernel launcher with its torch.library op and the op's autograd formula.

    A call takes the cheapest entry that serves it: the launcher itself (eager, no gradient to
    record), an ``autograd.Function`` over the launcher with the same ``setup_context`` and
    ``backward`` (eager, recording), or the op (traced, or tensor subclasses), which torch.compile
    sees as one node. The launcher takes the op's arguments in the op's order. ``backward``
    should launch its kernels through :func:`call_backward`; it is once-differentiable on every
    entry (the backward ops have no autograd of their own).
    """

    def __init__(self, name: str, op, launcher: Callable, setup_context: Callable, backward: Callable):
        op.register_autograd(backward, setup_context=setup_context)
        self.op, self.launcher = op, launcher

        # Old-style forward (ctx first): with a separate setup_context, Function.apply would
        # bind the arguments through inspect.signature on every call.
        def forward(ctx, *args):
            output = launcher(*args)
            setup_context(ctx, args, output)
            return output

        self.function = type(name, (torch.autograd.Function,), {
            "forward": staticmethod(forward),
            "backward": staticmethod(once_differentiable(backward)),
        })

    def __call__(self, *args):
        tensors = [a for a in args if isinstance(a, torch.Tensor)]
        if not eager(*tensors):
            return self.op(*args)
        if records_grad(*tensors):
            return self.function.apply(*args)
        return self.launcher(*args)


def call_backward(op, launcher: Callable, *args):
    """An autograd formula's backward kernels: the launcher in eager mode, the backward op
    where the backward is being traced."""
    tensors = [a for a in args if isinstance(a, torch.Tensor)]
    return (launcher if eager(*tensors) else op)(*args)
