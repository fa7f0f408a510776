"""Convolutions on channel-aligned tensors.

cuDNN's tensor-core convolutions want channel counts that are multiples of 8 (16-byte rows in
half precision); with others it pads or falls back to direct kernels several times slower. The
model's narrow tensors (the head's 1-, 4- and 17-channel ones, the RSTB bottleneck's C/4) are
therefore carried zero-padded to a multiple, and each convolution runs with its weights placed
into a zero kernel of the padded size: the same convolution, reading none of the padding and
writing exact zeros to it. A tensor may also carry a channel of ones (``aligned_cat(...,
ones=True)``) into which a convolution folds its bias (``fold_bias``): channels-last cuDNN
convolutions leave the bias to a separate broadcast add, a full pass over the output that here
costs as much as a fifth of the convolution. :class:`ReLUBeforeConv` rectifies a convolution's input in
place and, in the backward, masks the incoming gradient in place too. :func:`fused_conv3x3` runs
the same placed weights through ``aau_kernels.conv3x3``, whose triton backend applies a ReLU or
adds a residual before its one store.
"""
from __future__ import annotations

import functools
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

import aau_kernels as ak


def round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


def alignment(x: torch.Tensor, multiple: Optional[int] = None) -> int:
    """``multiple`` if given, else the alignment the convolutions on ``x`` need: 8 channels on
    CUDA (cuDNN's tensor cores), 1 elsewhere."""
    return multiple or (8 if x.is_cuda else 1)


def placed_weights(conv: nn.Conv2d, out_channels: int, in_channels: int, out_at: int = 0, in_at: int = 0,
                   fold_bias: bool = False) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """``conv``'s weight and bias placed at output channels ``out_at…`` and input channels
    ``in_at…`` of a zero kernel [out_channels, in_channels, k, k]. ``fold_bias``: the input
    holds ones in the channel right after those read; the bias goes to that channel's centre
    tap and none is returned (with 'same' padding the centre tap always reads the pixel itself,
    so it adds exactly the bias everywhere, in the convolution's own accumulator)."""
    weight, bias = conv.weight, conv.bias
    o, i, kh, kw = weight.shape
    if fold_bias and bias is not None:
        if kh % 2 == 0 or kw % 2 == 0 or tuple(conv.padding) != (kh // 2, kw // 2):
            raise ValueError(f"a bias folds into the centre tap of an odd kernel with 'same' padding, got "
                             f"{kh}x{kw} with padding {conv.padding}")
        tap = F.pad(bias.view(o, 1, 1, 1), (kw // 2, kw // 2, kh // 2, kh // 2))
        weight, bias, i = torch.cat([weight, tap], dim=1), None, i + 1
    if (o, i) != (out_channels, in_channels):  # (a zero-width F.pad breaks the ONNX export)
        weight = F.pad(weight, (0, 0, 0, 0, in_at, in_channels - in_at - i, out_at, out_channels - out_at - o))
    if bias is not None and o != out_channels:
        bias = F.pad(bias, (out_at, out_channels - out_at - o))
    return weight, bias


def aligned_conv(x: torch.Tensor, conv: nn.Conv2d, out_channels: int, out_at: int = 0, in_at: int = 0,
                 fold_bias: bool = False) -> torch.Tensor:
    """``conv`` on the channels ``in_at…`` of ``x``, written to channels ``out_at…`` of an
    ``out_channels``-channel output (zeros elsewhere); ``fold_bias``: see :func:`placed_weights`."""
    weight, bias = placed_weights(conv, out_channels, x.shape[1], out_at, in_at, fold_bias)
    return F.conv2d(x, weight, bias, padding=conv.padding)


def fused_conv3x3(x: torch.Tensor, conv: nn.Conv2d, out_channels: int, fold_bias: bool = False, relu: bool = False,
                  residual: Optional[torch.Tensor] = None, lead: Optional[torch.Tensor] = None,
                  backend: Optional[str] = None) -> torch.Tensor:
    """:func:`aligned_conv` of a 3×3 ``conv`` on all of ``x``'s channels (after ``lead``'s,
    which the op reads where they lie) through ``aau_kernels.conv3x3``, then ``relu`` or
    ``residual + ·`` in the same kernel; in x's dtype (autocast does not apply to the op: the
    caller casts)."""
    lead_channels = 0 if lead is None else lead.shape[1]
    weight, bias = placed_weights(conv, out_channels, lead_channels + x.shape[1], fold_bias=fold_bias)
    # In the op's dtype and layout here, where the placement writes them, not in a copy of the op's.
    weight, bias = ak.conv3x3_tap_major(weight, x.dtype), None if bias is None else bias.to(x.dtype)
    return ak.conv3x3(x, weight, bias, relu=relu, residual=residual, lead=lead, backend=backend)


def aligned_cat(tensors: list[torch.Tensor], multiple: int, ones: bool = False,
                dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """Channels-last concatenation [N, C, H, W], zero-padded to a multiple of ``multiple``
    channels, with ``ones``: a channel of ones right after the inputs (for a bias to fold
    into). Each input is copied once into its channels (``torch.cat`` would keep NCHW when the
    first input has one channel, and the padding and the relayout would be passes of their own).
    ``dtype``: the result's (default: the inputs' promoted dtype), converted in those copies."""
    dtype = dtype or functools.reduce(torch.promote_types, [t.dtype for t in tensors])
    n, _, h, w = tensors[0].shape
    channels = sum(t.shape[1] for t in tensors)
    out = torch.empty(n, round_up(channels + int(ones), multiple), h, w, dtype=dtype, device=tensors[0].device,
                      memory_format=torch.channels_last)
    at = 0
    for t in tensors:
        out[:, at : at + t.shape[1]] = t
        at += t.shape[1]
    if ones:
        out[:, at] = 1
        at += 1
    if at < out.shape[1]:
        out[:, at:] = 0
    return out


class _ReLUInPlace(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        ctx.mark_dirty(x)
        ctx.save_for_backward(x.relu_())
        return x

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        (out,) = ctx.saved_tensors
        if grad.is_contiguous() or grad.is_contiguous(memory_format=torch.channels_last):
            return torch.ops.aten.threshold_backward.grad_input(grad, out, 0, grad_input=grad)
        return torch.ops.aten.threshold_backward(grad, out, 0)  # expanded or overlapping: no writes


class ReLUBeforeConv(nn.Module):
    """``nn.ReLU(inplace=True)`` for a tensor whose only consumer is a convolution, with a
    backward that works in place too: it zeroes the incoming gradient where the output is 0
    instead of writing a new tensor. A convolution's input gradient is a fresh tensor that
    nothing else holds, so at full resolution this saves one activation-sized buffer per layer
    at the backward's peak (36 MB for the context adjustment's 64-channel hidden tensors at
    384×768). Elsewhere it would be wrong: a gradient shared with another input (a residual
    sum hands its gradient to both terms), passed in by the caller or kept by a hook would be
    overwritten. A gradient without a dense layout (an expanded one) is masked out of place.
    Not twice differentiable; under ``torch.compile`` and tracing it is a plain ``relu_``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad and not (torch.compiler.is_compiling() or torch.jit.is_tracing()):
            return _ReLUInPlace.apply(x)
        return x.relu_()
