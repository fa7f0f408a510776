"""3×3 convolution ('same' zero padding, stride 1) with its ReLU or residual add fused.

Not one of SPEC §1's three ops: the context adjustment layer runs its eight residual blocks at
full resolution, 24 → 64 and 64 → 16 channels, where cuDNN's kernels reach about a fifth of the
bytes floor and leave the ReLU and the residual add to passes of their own over 64- and
16-channel tensors (bench/results/h200/model_profile_compiled_triton_s2.md). The triton backend
computes a tile of pixels × all output channels per program, as nine tap GEMMs on channels-last
rows, and applies the ReLU or adds the residual before its one store. The model's context
adjustment layer calls it in inference on the triton backend.
"""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference

OP = "conv3x3"
dispatch.register(OP, "torch", reference.conv3x3)
dispatch.load_backends(__name__)


def conv3x3(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None, *, relu: bool = False,
            residual: Optional[torch.Tensor] = None, backend: Optional[str] = None) -> torch.Tensor:
    """``conv2d(x, weight, bias, padding=1)``, then ``relu`` or ``residual + ·`` (not both).

    x: ``[N, C, H, W]`` (channels-last is the layout the fused kernel reads without a copy);
    weight: ``[O, C, 3, 3]``; bias: ``[O]`` or None; residual: ``[N, O, H, W]`` in x's dtype.
    The convolution runs in x's dtype (weight and bias cast to it, as autocast would; autocast
    itself does not apply), accumulating in float32; the result has x's dtype and is
    channels-last. The torch backend rounds the convolution's output before the add, the fused
    one rounds once.
    """
    checks.tensor("x", x, 4, "[N, C, H, W]")
    checks.tensor("weight", weight, 4, "[O, C, 3, 3]")
    n, c, h, w = x.shape
    o = weight.shape[0]
    if tuple(weight.shape[1:]) != (c, 3, 3):
        raise ValueError(f"weight must have shape [O, C, 3, 3] = [O, {c}, 3, 3] for x of shape {tuple(x.shape)}, "
                         f"got {tuple(weight.shape)}")
    if bias is not None:
        checks.vector("bias", bias, o, "weight's output channels")
    if residual is not None:
        if relu:
            raise ValueError("relu and residual cannot be combined (the ReLU would come before the add)")
        checks.exact_shape("residual", residual, (n, o, h, w), "[N, O, H, W]")
        if residual.dtype != x.dtype:
            raise TypeError(f"residual has dtype {residual.dtype} but x has dtype {x.dtype}")
    checks.on_device_of("x", x, {"weight": weight, "bias": bias, "residual": residual})
    if not isinstance(relu, bool):
        raise TypeError(f"relu must be a bool, got {type(relu).__name__}")
    args, kwargs = (x, weight, bias, residual), dict(relu=relu)
    return dispatch.resolve(OP, backend, x.device, args, kwargs)(*args, **kwargs)
