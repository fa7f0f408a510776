"""A Linear with an optional layer norm before it and an optional residual add after it.

Not one of SPEC §1's three ops: the model's linears are narrow (48 to 768 input channels) and
memory-bound, and cuBLAS runs the widest-output ones at a fifth of their bytes floor (the Swin
blocks' qkv products at level 0: 114 µs against 24, bench/NOTES.md), with the layer norm before
them and the residual add after them as passes of their own. The triton backend normalises a
tile of whole rows in registers, multiplies it by every output column block in turn and adds
the bias and the residual before its one store: the normalised tensor never reaches memory.
Rows too wide for a tile of 64 take its layer norm kernel, then cuBLAS.
"""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference

OP = "linear"
dispatch.register(OP, "torch", reference.linear)
dispatch.load_backends(__name__)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None, *,
           norm_weight: Optional[torch.Tensor] = None, norm_bias: Optional[torch.Tensor] = None, eps: float = 1e-5,
           residual: Optional[torch.Tensor] = None, backend: Optional[str] = None) -> torch.Tensor:
    """``residual + F.linear(layer_norm(x), weight, bias)``; without ``norm_weight`` and
    ``norm_bias`` no norm, without ``residual`` no add.

    x: ``[..., K]``; weight: ``[N, K]``; bias: ``[N]``; norm_weight, norm_bias: ``[K]`` (both or
    neither); residual: ``[..., N]``. The product runs where ``nn.Linear`` would: in the autocast
    dtype when autocast is on for x's device, else in weight's dtype (which x, or the norm's
    output, must then have). The norm is ``aau_kernels.layer_norm`` (float32 statistics) with
    its output in the product's dtype. The result has the product's dtype, or with a residual
    the promotion of both (the float32 residual stream stays float32 under autocast); the torch
    backend rounds the product before the add, the fused one rounds once.
    """
    checks.rows("x", x, "K")
    checks.tensor("weight", weight, 2, "[N, K]")
    n, k = weight.shape
    if x.shape[-1] != k:
        raise ValueError(f"x's last dimension ({x.shape[-1]}) must match weight's input features: weight has "
                         f"shape {tuple(weight.shape)}")
    if bias is not None:
        checks.vector("bias", bias, n, "weight's output features")
    checks.norm_prologue(norm_weight, norm_bias, k, eps)
    if residual is not None:
        checks.exact_shape("residual", residual, (*x.shape[:-1], n), "[..., N]")
    checks.on_device_of("x", x, {"weight": weight, "bias": bias, "norm_weight": norm_weight, "norm_bias": norm_bias,
                                 "residual": residual})
    device = x.device.type
    if torch.is_autocast_enabled(device):
        dtype = torch.get_autocast_dtype(device)
        weight, bias = weight.to(dtype), None if bias is None else bias.to(dtype)
        if norm_weight is None:
            x = x.to(dtype)
    else:
        given = x.dtype if norm_weight is None else torch.promote_types(x.dtype, norm_weight.dtype)
        if given != weight.dtype or (bias is not None and bias.dtype != weight.dtype):
            raise TypeError(f"outside autocast the product's input ({given}), weight ({weight.dtype}) and bias "
                            f"({None if bias is None else bias.dtype}) must have one dtype")
    args, kwargs = (x, weight, bias, norm_weight, norm_bias, residual), dict(eps=float(eps))
    return dispatch.resolve(OP, backend, x.device, args, kwargs)(*args, **kwargs)
