"""The model's one rule for activation recomputation (config ``recompute``)."""
from __future__ import annotations

from typing import Callable

import torch
from torch.utils.checkpoint import checkpoint


def recomputed(fn: Callable, *args, recompute: bool):
    """``fn(*args)``; with ``recompute`` and autograd on, through ``torch.utils.checkpoint``: only
    the inputs are kept and ``fn`` runs again in the backward. Non-reentrant, without RNG state:
    nothing random runs inside, and reading the CUDA RNG state would break graph capture."""
    if recompute and torch.is_grad_enabled():
        return checkpoint(fn, *args, use_reentrant=False, preserve_rng_state=False)
    return fn(*args)
