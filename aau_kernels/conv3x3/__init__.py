"""3×3 convolution ('same' zero padding, stride 1) with its ReLU or residual add fused.

Not one of SPEC §1's three ops: the context adjustment layer runs its eight residual blocks at
full resolution, 24 → 64 and 64 → 16 channels, where cuDNN's kernels reach about a fifth of the
bytes floor and leave the ReLU and the residual add to passes of their own over 64- and
16-channel tensors (bench/results/h200/model_profile_compiled_triton_s2.md). The triton backend
computes a tile of pixels × all output channels per program, as nine tap GEMMs on channels-last
rows, and applies the ReLU or adds the residual before its one store. ``lead`` channels are
read where they lie, as if concatenated before x's: a block's conv1 reads the normalised
disparity and the 16 features as they are, where [d, x, ones, zeros] (24 channels) would be a
pass of its own and half again the GEMM's depth. The model's context adjustment layer calls it
in inference on the triton backend.
"""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference
from .layout import tap_rows

OP = "conv3x3"
dispatch.register(OP, "torch", reference.conv3x3)
dispatch.load_backends(__name__)


def tap_major(weight: torch.Tensor, dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """``weight`` ([O, C, 3, 3]) in ``dtype`` (default: its own), the same shape and values, laid
    out in memory as [3, 3, C, O]: the triton backend reads it without a copy of its own. A
    model that prepares its weights every call (weight norm, placement) can have this layout
    written in the same pass (under torch.compile, in the same kernel)."""
    checks.tensor("weight", weight, 4, "[O, C, 3, 3]")
    if weight.shape[2:] != (3, 3):
        raise ValueError(f"weight must have shape [O, C, 3, 3], got {tuple(weight.shape)}")
    dtype = weight.dtype if dtype is None else checks.float_dtype("dtype", dtype)
    return tap_rows(weight, dtype).permute(3, 2, 0, 1)


def conv3x3(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None, *, relu: bool = False,
            residual: Optional[torch.Tensor] = None, lead: Optional[torch.Tensor] = None,
            backend: Optional[str] = None) -> torch.Tensor:
    """``conv2d(x, weight, bias, padding=1)``, then ``relu`` or ``residual + ·`` (not both).

    x: ``[N, C, H, W]`` (channels-last is the layout the fused kernel reads without a copy);
    weight: ``[O, L + C, 3, 3]``; bias: ``[O]`` or None; residual: ``[N, O, H, W]`` in x's dtype;
    lead: ``[N, L, H, W]`` in x's dtype or None (L = 0): channels convolved as if concatenated
    before x's (``conv2d(cat([lead, x], 1), ...)``), which the fused kernel reads where they lie.
    The convolution runs in x's dtype (weight and bias cast to it, as autocast would; autocast
    itself does not apply; a weight from :func:`tap_major` in x's dtype is read without a copy),
    accumulating in float32; the result has x's dtype and is channels-last. The torch backend
    rounds the convolution's output before the add, the fused one rounds once.
    """
    checks.tensor("x", x, 4, "[N, C, H, W]")
    checks.tensor("weight", weight, 4, "[O, C, 3, 3]")
    n, c, h, w = x.shape
    o = weight.shape[0]
    lead_c = 0
    if lead is not None:
        checks.tensor("lead", lead, 4, "[N, L, H, W]")
        lead_c = lead.shape[1]
        if (lead.shape[0], *lead.shape[2:]) != (n, h, w):
            raise ValueError(f"lead must have shape [N, L, H, W] = [{n}, L, {h}, {w}] for x of shape {tuple(x.shape)}, "
                             f"got {tuple(lead.shape)}")
        if lead.dtype != x.dtype:
            raise TypeError(f"lead has dtype {lead.dtype} but x has dtype {x.dtype}")
    if tuple(weight.shape[1:]) != (lead_c + c, 3, 3):
        layout = f"[O, L + C, 3, 3] = [O, {lead_c} + {c}, 3, 3]" if lead_c else f"[O, C, 3, 3] = [O, {c}, 3, 3]"
        raise ValueError(f"weight must have shape {layout} for x of shape {tuple(x.shape)}, got {tuple(weight.shape)}")
    if bias is not None:
        checks.vector("bias", bias, o, "weight's output channels")
    if residual is not None:
        if relu:
            raise ValueError("relu and residual cannot be combined (the ReLU would come before the add)")
        checks.exact_shape("residual", residual, (n, o, h, w), "[N, O, H, W]")
        if residual.dtype != x.dtype:
            raise TypeError(f"residual has dtype {residual.dtype} but x has dtype {x.dtype}")
    checks.on_device_of("x", x, {"weight": weight, "bias": bias, "residual": residual, "lead": lead})
    if not isinstance(relu, bool):
        raise TypeError(f"relu must be a bool, got {type(relu).__name__}")
    args, kwargs = (x, weight, bias, residual, lead), dict(relu=relu)
    return dispatch.resolve(OP, backend, x.device, args, kwargs)(*args, **kwargs)
