"""Pure-PyTorch log-domain Sinkhorn with a dustbin: the definition of SPEC §1.3.

The unrolled loop; autograd through it is the gradient every backend must reproduce.
"""
from __future__ import annotations

import math

import torch

from ..checks import compute_dtype


def with_dustbin(scores: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Z [R, n+1, m+1]: scores with a last row and column (corner included) equal to phi."""
    r, n, m = scores.shape
    column = phi.expand(r, n, 1)
    row = phi.expand(r, 1, m + 1)
    return torch.cat([torch.cat([scores, column], dim=2), row], dim=1)


def log_marginals(n: int, m: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """log μ (n+1) and log ν (m+1): 1/(n+m) per real entry, m/(n+m) and n/(n+m) for the dustbins."""
    log_mu = torch.full((n + 1,), -math.log(n + m), dtype=dtype, device=device)
    log_nu = torch.full((m + 1,), -math.log(n + m), dtype=dtype, device=device)
    # Slices, not single elements: a Python number stored into one element of a CUDA tensor
    # goes through a CPU tensor and a synchronising copy (which CUDA graphs cannot capture).
    log_mu[n:] = math.log(m) - math.log(n + m)
    log_nu[m:] = math.log(n) - math.log(n + m)
    return log_mu, log_nu


def sinkhorn(scores: torch.Tensor, phi: torch.Tensor, *, iters: int) -> torch.Tensor:
    dt = compute_dtype(scores.dtype)
    z = with_dustbin(scores.to(dt), phi.to(dt).reshape(()))
    r, n1, m1 = z.shape
    log_mu, log_nu = log_marginals(n1 - 1, m1 - 1, dt, z.device)
    u = z.new_zeros(r, n1)
    v = z.new_zeros(r, m1)
    for _ in range(iters):
        v = log_nu - torch.logsumexp(z + u[:, :, None], dim=1)
        u = log_mu - torch.logsumexp(z + v[:, None, :], dim=2)
    return z + u[:, :, None] + v[:, None, :] + math.log(n1 + m1 - 2)


def copying(impl):
    """``sinkhorn_`` from an out-of-place ``impl``: log T of ``plan[:, :n, :m]`` computed, then
    copied over ``plan`` (same values as in place, no memory saved), and its rows' argmax."""

    def sinkhorn_(plan: torch.Tensor, phi: torch.Tensor, *, iters: int, best=None) -> torch.Tensor:
        plan.copy_(impl(plan[:, :-1, :-1], phi, iters=iters))
        if best is not None:
            best.copy_(plan[:, :-1, :-1].argmax(dim=-1))
        return plan

    return sinkhorn_
