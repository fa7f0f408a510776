"""row_attention and row_logits on the CPU extension: the ``cpp`` backend (csrc/row_attention.cpp).

Functional custom ops ``aau_kernels::row_attention_cpp_fwd/_bwd`` and
``aau_kernels::row_logits_cpp_fwd/_bwd`` (fake implementations and autograd registered) around
C++ kernels that read q, k, v and the tables through their strides and fill the buffers
allocated here. float16/bfloat16 are computed in float32 (converted at this boundary;
row_attention returns the input dtype, row_logits float32); float64 runs natively. The
row_attention backward recomputes each query row from the saved log-sum-exp ``[R, heads, Wq]``.
"""
from __future__ import annotations

from typing import Optional

import torch

import aau_kernels._C  # noqa: F401  (registers torch.ops.aau_kernels_C)

from .. import dispatch
from . import reference

_kernels = torch.ops.aau_kernels_C
MASK_CODES = {None: 0, "lower": 1, "upper": 2}  # csrc/common.h: enum Mask


def new_buffer(shape, dtype: torch.dtype) -> torch.Tensor:
    """A buffer the kernel overwrites completely (tests swap in a NaN-filled one)."""
    return torch.empty(shape, dtype=dtype)


def _compute_dtype(q: torch.Tensor) -> torch.dtype:
    return torch.float64 if q.dtype == torch.float64 else torch.float32


def _options(k: torch.Tensor, kv_len: Optional[int], mask: Optional[str]) -> tuple[int, int]:
    return k.shape[2] if kv_len is None else kv_len, MASK_CODES[mask]


@torch.library.custom_op("aau_kernels::row_attention_cpp_fwd", mutates_args=())
def _attention_forward(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    pq: torch.Tensor,
    pk: torch.Tensor,
    scale: float,
    kv_len: Optional[int],
    mask: Optional[str],
) -> tuple[torch.Tensor, torch.Tensor]:
    dt = _compute_dtype(q)
    out, lse = new_buffer(q.shape, dt), new_buffer(q.shape[:3], dt)
    tensors = (t.to(dt) for t in (q, k, v, pq, pk))
    _kernels.row_attention_fwd(*tensors, out, lse, scale, *_options(k, kv_len, mask))
    return out.to(q.dtype), lse


@_attention_forward.register_fake
def _(q, k, v, pq, pk, scale, kv_len, mask):
    return q.new_empty(q.shape), q.new_empty(q.shape[:3], dtype=_compute_dtype(q))


@torch.library.custom_op("aau_kernels::row_attention_cpp_bwd", mutates_args=())
def _attention_backward_op(
    grad_out: torch.Tensor,
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    pq: torch.Tensor,
    pk: torch.Tensor,
    lse: torch.Tensor,
    scale: float,
    kv_len: Optional[int],
    mask: Optional[str],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    dt = _compute_dtype(q)
    grads = [new_buffer(t.shape, dt) for t in (q, k, v, pq, pk)]
    tensors = (t.to(dt) for t in (grad_out, q, k, v, pq, pk))
    _kernels.row_attention_bwd(*tensors, lse, *grads, scale, *_options(k, kv_len, mask))
    return tuple(g.to(t.dtype) for g, t in zip(grads, (q, k, v, pq, pk)))


@_attention_backward_op.register_fake
def _(grad_out, q, k, v, pq, pk, lse, scale, kv_len, mask):
    return tuple(t.new_empty(t.shape) for t in (q, k, v, pq, pk))


def _attention_setup_context(ctx, inputs, output):
    q, k, v, pq, pk, *options = inputs
    ctx.save_for_backward(q, k, v, pq, pk, output[1])
    ctx.options = options


def _attention_backward(ctx, grad_out, _grad_lse):
    q, k, v, pq, pk, lse = ctx.saved_tensors
    return (*_attention_backward_op(grad_out, q, k, v, pq, pk, lse, *ctx.options), None, None, None)


_attention_forward.register_autograd(_attention_backward, setup_context=_attention_setup_context)


@torch.library.custom_op("aau_kernels::row_logits_cpp_fwd", mutates_args=())
def _logits_forward(
    q: torch.Tensor, k: torch.Tensor, pq: torch.Tensor, pk: torch.Tensor, scale: float, kv_len: Optional[int],
    mask: Optional[str],
) -> torch.Tensor:
    dt = _compute_dtype(q)
    out = new_buffer((q.shape[0], q.shape[2], k.shape[2]), dt)
    _kernels.row_logits_fwd(*(t.to(dt) for t in (q, k, pq, pk)), out, scale, *_options(k, kv_len, mask))
    return out


@_logits_forward.register_fake
def _(q, k, pq, pk, scale, kv_len, mask):
    return q.new_empty((q.shape[0], q.shape[2], k.shape[2]), dtype=_compute_dtype(q))


@torch.library.custom_op("aau_kernels::row_logits_cpp_bwd", mutates_args=())
def _logits_backward_op(
    grad_out: torch.Tensor, q: torch.Tensor, k: torch.Tensor, pq: torch.Tensor, pk: torch.Tensor, scale: float,
    kv_len: Optional[int], mask: Optional[str],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    dt = _compute_dtype(q)
    grads = [new_buffer(t.shape, dt) for t in (q, k, pq, pk)]
    tensors = (t.to(dt) for t in (grad_out, q, k, pq, pk))
    _kernels.row_logits_bwd(*tensors, *grads, scale, *_options(k, kv_len, mask))
    return tuple(g.to(t.dtype) for g, t in zip(grads, (q, k, pq, pk)))


@_logits_backward_op.register_fake
def _(grad_out, q, k, pq, pk, scale, kv_len, mask):
    return tuple(t.new_empty(t.shape) for t in (q, k, pq, pk))


def _logits_setup_context(ctx, inputs, output):
    q, k, pq, pk, *options = inputs
    ctx.save_for_backward(q, k, pq, pk)
    ctx.options = options


def _logits_backward(ctx, grad_out):
    return (*_logits_backward_op(grad_out, *ctx.saved_tensors, *ctx.options), None, None, None)


_logits_forward.register_autograd(_logits_backward, setup_context=_logits_setup_context)


def row_attention(q, k, v, pq, pk, *, scale: float, kv_len: Optional[int], mask: Optional[str]) -> torch.Tensor:
    return _attention_forward(q, k, v, pq, pk, scale, kv_len, mask)[0]


def row_logits(q, k, pq, pk, *, scale: float, kv_len: Optional[int], mask: Optional[str]) -> torch.Tensor:
    return _logits_forward(q, k, pq, pk, scale, kv_len, mask)


def unsupported(q, *args, **kwargs) -> Optional[str]:
    return None if q.device.type == "cpu" else f"the cpp backend runs on CPU tensors, got {q.device.type}"


dispatch.register("row_attention", "cpp", row_attention, unsupported)
dispatch.register("row_logits", "cpp", row_logits, unsupported)
dispatch.register("row_logits_out", "cpp", reference.copying_out(row_logits), unsupported)
