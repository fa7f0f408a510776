"""window_attention on the CPU extension: the ``cpp`` backend (kernels in csrc/window_attention.cpp).

``aau_kernels::window_attention_cpp_fwd`` / ``_bwd`` are functional custom ops (fake
implementations and autograd registered, one node under ``torch.compile``) around the C++
kernels, which read q, k, v and the table through their strides and fill the buffers allocated
here. float16/bfloat16 are computed in float32 (converted at this boundary, results returned in
the input dtype); float64 runs natively. The backward recomputes the attention from the saved
per-query log-sum-exp ``[B, H, W, heads]``.
"""
from __future__ import annotations

import torch

import aau_kernels._C  # noqa: F401  (registers torch.ops.aau_kernels_C)

from .. import dispatch

_kernels = torch.ops.aau_kernels_C


def new_buffer(shape, dtype: torch.dtype) -> torch.Tensor:
    """A buffer the kernel overwrites completely (tests swap in a NaN-filled one)."""
    return torch.empty(shape, dtype=dtype)


def _compute_dtype(q: torch.Tensor) -> torch.dtype:
    return torch.float64 if q.dtype == torch.float64 else torch.float32


@torch.library.custom_op("aau_kernels::window_attention_cpp_fwd", mutates_args=())
def _forward(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, table: torch.Tensor, window: int, shift: int, scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    dt = _compute_dtype(q)
    out, lse = new_buffer(q.shape, dt), new_buffer(q.shape[:4], dt)
    _kernels.window_attention_fwd(q.to(dt), k.to(dt), v.to(dt), table.to(dt), out, lse, window, shift, scale)
    return out.to(q.dtype), lse


@_forward.register_fake
def _(q, k, v, table, window, shift, scale):
    return q.new_empty(q.shape), q.new_empty(q.shape[:4], dtype=_compute_dtype(q))


@torch.library.custom_op("aau_kernels::window_attention_cpp_bwd", mutates_args=())
def _backward_op(
    grad_out: torch.Tensor,
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    table: torch.Tensor,
    lse: torch.Tensor,
    window: int,
    shift: int,
    scale: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    dt = _compute_dtype(q)
    dq, dk, dv = (new_buffer(q.shape, dt) for _ in range(3))
    dtable = new_buffer(table.shape, dt)
    _kernels.window_attention_bwd(
        grad_out.to(dt), q.to(dt), k.to(dt), v.to(dt), table.to(dt), lse, dq, dk, dv, dtable, window, shift, scale
    )
    return dq.to(q.dtype), dk.to(k.dtype), dv.to(v.dtype), dtable.to(table.dtype)


@_backward_op.register_fake
def _(grad_out, q, k, v, table, lse, window, shift, scale):
    return q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape), table.new_empty(table.shape)


def _setup_context(ctx, inputs, output):
    q, k, v, table, window, shift, scale = inputs
    ctx.save_for_backward(q, k, v, table, output[1])
    ctx.options = (window, shift, scale)


def _backward(ctx, grad_out, _grad_lse):
    q, k, v, table, lse = ctx.saved_tensors
    return (*_backward_op(grad_out, q, k, v, table, lse, *ctx.options), None, None, None)


_forward.register_autograd(_backward, setup_context=_setup_context)


def window_attention(q, k, v, table, *, window: int, shift: int, scale: float) -> torch.Tensor:
    return _forward(q, k, v, table, window, shift, scale)[0]


def unsupported(q, k, v, table, *, window: int, shift: int, scale: float):
    return None if q.device.type == "cpu" else f"the cpp backend runs on CPU tensors, got {q.device.type}"


dispatch.register("window_attention", "cpp", window_attention, unsupported)
