"""Batched log-domain optimal transport with a dustbin (SPEC §1.3)."""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference

OP = "sinkhorn"
dispatch.register(OP, "torch", reference.sinkhorn)
dispatch.register(OP + "_", "torch", reference.copying(reference.sinkhorn))
dispatch.load_backends(__name__)


def sinkhorn(scores: torch.Tensor, phi: torch.Tensor, *, iters: int = 10, backend: Optional[str] = None) -> torch.Tensor:
    """Log transport plan ``[R, n+1, m+1]`` of ``scores`` ``[R, n, m]`` with dustbin score ``phi``.

    Real rows of ``exp(result)`` sum to 1. Float32 result (float64 for float64 scores).
    ``scores`` may hold −inf; ``phi`` is a scalar tensor (learnable).
    """
    checks.tensor("scores", scores, 3, "[R, n, m]")
    _check_phi(phi, scores)
    iters = checks.positive_int("iters", iters, minimum=0)
    args, kwargs = (scores, phi), dict(iters=iters)
    return dispatch.resolve(OP, backend, scores.device, args, kwargs)(*args, **kwargs)


def sinkhorn_(plan: torch.Tensor, phi: torch.Tensor, *, iters: int = 10, best: Optional[torch.Tensor] = None,
              backend: Optional[str] = None) -> torch.Tensor:
    """In-place :func:`sinkhorn`: ``plan`` ``[R, n+1, m+1]`` holds the scores in ``plan[:, :n, :m]``
    (its last row and column are not read) and is overwritten with their log transport plan.

    For inference: one buffer instead of scores plus plan (the fused backend writes into the
    scores' memory; the others compute out of place and copy). Records no gradient.
    ``plan`` is float32, or float64 (torch and cpp backends).

    ``best``: a contiguous int64 ``[R, n]`` tensor, overwritten with
    ``plan[:, :n, :m].argmax(-1)`` of the result (the first of equal maxima); the fused backend
    finds it in its last pass, without reading the plan again. The scores must then be finite
    or −inf and phi finite (a NaN in the plan has no defined argmax there).
    """
    checks.tensor("plan", plan, 3, "[R, n+1, m+1]")
    if plan.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"plan must be float32 or float64 (the dtype of sinkhorn's result), got {plan.dtype}")
    if plan.shape[1] < 2 or plan.shape[2] < 2:
        raise ValueError(f"plan must have shape [R, n+1, m+1] with n, m >= 1, got {tuple(plan.shape)}")
    _check_phi(phi, plan)
    checks.writable("plan", plan, {"phi": phi})
    if torch.is_grad_enabled() and (plan.requires_grad or phi.requires_grad):
        raise RuntimeError("sinkhorn_ overwrites its input and records no gradient: call it under torch.no_grad(), "
                           "or use sinkhorn")
    iters = checks.positive_int("iters", iters, minimum=0)
    if best is not None:
        if not isinstance(best, torch.Tensor) or best.dtype != torch.int64:
            raise TypeError(f"best must be an int64 tensor, got {getattr(best, 'dtype', type(best).__name__)}")
        if tuple(best.shape) != (plan.shape[0], plan.shape[1] - 1):
            raise ValueError(f"best must have shape [R, n] = {[plan.shape[0], plan.shape[1] - 1]}, got {tuple(best.shape)}")
        if not best.is_contiguous():
            raise ValueError(f"best must be contiguous, got strides {best.stride()}")
        if best.device != plan.device:
            raise ValueError(f"best is on {best.device} but the plan is on {plan.device}")
        checks.writable("best", best, {"plan": plan, "phi": phi})
    args, kwargs = (plan, phi), dict(iters=iters, best=best)
    return dispatch.resolve(OP + "_", backend, plan.device, args, kwargs)(*args, **kwargs)


def _check_phi(phi, scores: torch.Tensor) -> None:
    if not isinstance(phi, torch.Tensor):
        raise TypeError(f"phi must be a scalar torch.Tensor, got {type(phi).__name__}")
    if phi.numel() != 1:
        raise ValueError(f"phi must be a scalar tensor (one element), got shape {tuple(phi.shape)}")
    if phi.dtype not in checks.FLOAT_DTYPES:
        raise TypeError(f"phi must have a floating dtype in {checks.FLOAT_DTYPES}, got {phi.dtype}")
    if phi.device != scores.device:
        raise ValueError(f"phi is on {phi.device} but the scores are on {scores.device}")
