"""Layer normalisation over the last dimension with float32 statistics, alone or after a residual add.

Not one of SPEC §1's three ops: at the model's channel counts (48–768) torch's CUDA kernel
spends one thread block per row, and the model's 55 layer norms took a quarter of its GPU time
(bench/results/model_profile_s2.md). The triton backend normalises a tile of rows per program.
``add_layer_norm`` fuses the residual add before a norm (the Swin blocks' ``x + attn(...)``),
which was a separate elementwise kernel whose output the norm read again.
"""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference

OP = "layer_norm"
ADD_OP = "add_layer_norm"
dispatch.register(OP, "torch", reference.layer_norm)
dispatch.register(ADD_OP, "torch", reference.add_layer_norm)
dispatch.load_backends(__name__)


def layer_norm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, *, eps: float = 1e-5,
               out_dtype: Optional[torch.dtype] = None, backend: Optional[str] = None) -> torch.Tensor:
    """``(x − mean) / sqrt(var + eps) · weight + bias`` over the last dimension of ``x``
    (``[..., C]``; ``weight``, ``bias``: ``[C]``), statistics in float32 (float64 for float64 x).

    The result has ``out_dtype``, by default the promotion of x's and weight's dtypes — what
    ``torch.nn.functional.layer_norm`` gives under CUDA autocast (float32 for half x and float32
    weights; CPU autocast would keep x's dtype, this op does not); a layer that feeds a Linear
    under autocast can ask for the autocast dtype.
    """
    _check_norm_arguments(x, weight, bias, eps)
    out_dtype = _output_dtype(out_dtype, x.dtype, weight.dtype)
    args, kwargs = (x, weight, bias), dict(eps=float(eps), out_dtype=out_dtype)
    return dispatch.resolve(OP, backend, x.device, args, kwargs)(*args, **kwargs)


def add_layer_norm(x: torch.Tensor, residual: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, *,
                   eps: float = 1e-5, out_dtype: Optional[torch.dtype] = None,
                   backend: Optional[str] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(total, layer_norm(total, weight, bias, eps=eps, out_dtype=out_dtype))`` with
    ``total = x + residual``, exactly torch's add (dtype the promotion of x's and residual's, e.g.
    float32 for a float32 stream plus a bfloat16 branch). The norm is of the rounded total, as a
    separate ``layer_norm`` call on it would be; ``out_dtype`` defaults to the promotion of the
    total's and weight's dtypes. ``residual`` must have x's shape and device (no broadcasting).
    """
    _check_norm_arguments(x, weight, bias, eps)
    checks.tensor("residual", residual, x.dim(), f"{list(x.shape)} like x")
    checks.same_shape("residual", residual, "x", x)
    if residual.device != x.device:
        raise ValueError(f"residual is on {residual.device} but x is on {x.device}")
    out_dtype = _output_dtype(out_dtype, torch.promote_types(x.dtype, residual.dtype), weight.dtype)
    args, kwargs = (x, residual, weight, bias), dict(eps=float(eps), out_dtype=out_dtype)
    return dispatch.resolve(ADD_OP, backend, x.device, args, kwargs)(*args, **kwargs)


def _check_norm_arguments(x, weight, bias, eps) -> None:
    checks.rows("x", x, "C")
    c = x.shape[-1]
    checks.tensor("weight", weight, 1, f"[{c}]")
    checks.tensor("bias", bias, 1, f"[{c}]")
    if weight.shape[0] != c or bias.shape[0] != c:
        raise ValueError(f"weight and bias must have shape [{c}] (x's last dimension), got "
                         f"{tuple(weight.shape)} and {tuple(bias.shape)}")
    checks.same_device_dtype({"weight": weight, "bias": bias})
    if weight.device != x.device:
        raise ValueError(f"weight is on {weight.device} but x is on {x.device}")
    checks.positive_float("eps", eps)


def _output_dtype(out_dtype: Optional[torch.dtype], normalised: torch.dtype, weight: torch.dtype) -> torch.dtype:
    if out_dtype is None:
        return torch.promote_types(normalised, weight)
    return checks.float_dtype("out_dtype", out_dtype)
