"""sinkhorn on the CPU extension: the ``cpp`` backend (kernels in csrc/sinkhorn.cpp).

Functional custom ops ``aau_kernels::sinkhorn_cpp_fwd`` / ``_bwd`` (fake implementations and
autograd registered) around C++ kernels that read the scores through their strides. The
forward saves the potentials of every iteration (``[R, iters, n+1]`` and ``[R, iters, m+1]``)
and its own output, log T, from which the backward rebuilds the scores; it replays the unrolled
loop from them, so its extra memory is O(R·(n+m)·iters) beyond what the caller holds. Float32
(float16/bfloat16 scores converted here), float64 natively.
"""
from __future__ import annotations

import math
from typing import Optional

import torch

import aau_kernels._C  # noqa: F401  (registers torch.ops.aau_kernels_C)

from .. import dispatch
from . import reference

_kernels = torch.ops.aau_kernels_C


def new_buffer(shape, dtype: torch.dtype) -> torch.Tensor:
    """A buffer the kernel overwrites completely (tests swap in a NaN-filled one)."""
    return torch.empty(shape, dtype=dtype)


def _compute_dtype(scores: torch.Tensor) -> torch.dtype:
    return torch.float64 if scores.dtype == torch.float64 else torch.float32


def _shapes(scores: torch.Tensor, iters: int):
    r, n, m = scores.shape
    return (r, n + 1, m + 1), (r, iters, n + 1), (r, iters, m + 1)


@torch.library.custom_op("aau_kernels::sinkhorn_cpp_fwd", mutates_args=())
def _forward(scores: torch.Tensor, phi: torch.Tensor, iters: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    dt = _compute_dtype(scores)
    out, u_hist, v_hist = (new_buffer(shape, dt) for shape in _shapes(scores, iters))
    _kernels.sinkhorn_fwd(scores.to(dt), phi.to(dt).reshape(()), out, u_hist, v_hist, iters)
    return out, u_hist, v_hist


@_forward.register_fake
def _(scores, phi, iters):
    dt = _compute_dtype(scores)
    return tuple(scores.new_empty(shape, dtype=dt) for shape in _shapes(scores, iters))


@torch.library.custom_op("aau_kernels::sinkhorn_cpp_bwd", mutates_args=())
def _backward_op(
    grad_out: torch.Tensor, scores: torch.Tensor, phi: torch.Tensor, u_hist: torch.Tensor, v_hist: torch.Tensor,
    iters: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    dt = _compute_dtype(scores)
    dscores, dphi = new_buffer(scores.shape, dt), new_buffer((), dt)
    _kernels.sinkhorn_bwd(grad_out.to(dt), scores.to(dt), phi.to(dt).reshape(()), u_hist, v_hist, dscores, dphi, iters)
    return dscores.to(scores.dtype), dphi.reshape(phi.shape).to(phi.dtype)


@_backward_op.register_fake
def _(grad_out, scores, phi, u_hist, v_hist, iters):
    return scores.new_empty(scores.shape), phi.new_empty(phi.shape)


def _setup_context(ctx, inputs, output):
    scores, phi, iters = inputs
    ctx.save_for_backward(output[0], phi, output[1], output[2])  # log T, not the scores
    ctx.iters, ctx.scores_dtype = iters, scores.dtype


def _scores_of_plan(log_plan: torch.Tensor, u_hist: torch.Tensor, v_hist: torch.Tensor) -> torch.Tensor:
    """The scores rebuilt from the forward's output: log T = Z + u_T + v_T + log(n+m) (rounding
    of the potentials only; −inf stays −inf). The caller holds log T anyway (the loss reads it),
    so the backward keeps no second tensor of the scores' size, as the triton backend."""
    n, m = log_plan.shape[1] - 1, log_plan.shape[2] - 1
    z = log_plan[:, :n, :m] - math.log(n + m)
    if u_hist.shape[1]:
        z = z - u_hist[:, -1, :n, None] - v_hist[:, -1, None, :m]
    return z


def _backward(ctx, grad_out, _grad_u, _grad_v):
    log_plan, phi, u_hist, v_hist = ctx.saved_tensors
    d_scores, d_phi = _backward_op(grad_out, _scores_of_plan(log_plan, u_hist, v_hist), phi, u_hist, v_hist, ctx.iters)
    return d_scores.to(ctx.scores_dtype), d_phi, None


_forward.register_autograd(_backward, setup_context=_setup_context)


def sinkhorn(scores: torch.Tensor, phi: torch.Tensor, *, iters: int) -> torch.Tensor:
    return _forward(scores, phi, iters)[0]


def unsupported(scores: torch.Tensor, phi: torch.Tensor, *, iters: int, best=None) -> Optional[str]:
    return None if scores.device.type == "cpu" else f"the cpp backend runs on CPU tensors, got {scores.device.type}"


dispatch.register("sinkhorn", "cpp", sinkhorn, unsupported)
dispatch.register("sinkhorn_", "cpp", reference.copying(sinkhorn), unsupported)
