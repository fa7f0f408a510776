"""Batched log-domain optimal transport with a dustbin (SPEC §1.3)."""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference

OP = "sinkhorn"
dispatch.register(OP, "torch", reference.sinkhorn)
dispatch.load_backends(__name__)


def sinkhorn(scores: torch.Tensor, phi: torch.Tensor, *, iters: int = 10, backend: Optional[str] = None) -> torch.Tensor:
    """Log transport plan ``[R, n+1, m+1]`` of ``scores`` ``[R, n, m]`` with dustbin score ``phi``.

    Real rows of ``exp(result)`` sum to 1. Float32 result (float64 for float64 scores).
    ``scores`` may hold −inf; ``phi`` is a scalar tensor (learnable).
    """
    checks.tensor("scores", scores, 3, "[R, n, m]")
    if not isinstance(phi, torch.Tensor):
        raise TypeError(f"phi must be a scalar torch.Tensor, got {type(phi).__name__}")
    if phi.numel() != 1:
        raise ValueError(f"phi must be a scalar tensor (one element), got shape {tuple(phi.shape)}")
    if phi.dtype not in checks.FLOAT_DTYPES:
        raise TypeError(f"phi must have a floating dtype in {checks.FLOAT_DTYPES}, got {phi.dtype}")
    if phi.device != scores.device:
        raise ValueError(f"phi is on {phi.device} but scores is on {scores.device}")
    iters = checks.positive_int("iters", iters, minimum=0)
    args, kwargs = (scores, phi), dict(iters=iters)
    return dispatch.resolve(OP, backend, scores.device, args, kwargs)(*args, **kwargs)
