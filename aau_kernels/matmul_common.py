"""What the Triton matmul kernels (``linear``, ``mlp``, ``conv3x3``) share: the input rows with
their optional layer norm, the epilogue, the backward's recomputed norm, and the first step of
the routes that leave the fused kernel to cuBLAS (the norm on its own)."""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from .layer_norm import triton as layer_norm_triton
from .layer_norm.triton import normalise_rows


def dot_width(channels: int) -> int:
    """A channel count padded for a tile: a power of two, at least 16 (tl.dot's smallest)."""
    return max(16, triton.next_power_of_2(channels))


@triton.jit
def product_rows(X, W, NORM_W, NORM_B, rows, cols, M, K, eps, NORM: tl.constexpr, UPCAST: tl.constexpr):
    """The ``[rows, cols]`` tile of the row-major ``[M, K]`` input X (rows int64, padding 0),
    layer-normalised with float32 statistics when ``NORM``, rounded once to W's dtype (the
    product's); float32 for the interpreter's dot when ``UPCAST``."""
    x = tl.load(X + rows[:, None] * K + cols[None, :], mask=(rows < M)[:, None] & (cols < K)[None, :], other=0.0)
    if NORM:
        x, _, _ = normalise_rows(x.to(tl.float32), cols, K, NORM_W, NORM_B, eps)
    x = x.to(W.dtype.element_ty)
    if UPCAST:
        x = x.to(tl.float32)
    return x


@triton.jit
def bias_relu_residual_store(acc, Y, B, RESIDUAL, rows, cols, M, N,
                             HAS_BIAS: tl.constexpr, RELU: tl.constexpr, HAS_RESIDUAL: tl.constexpr):
    """Stores ``acc`` (float32 [rows, cols] of the row-major ``[M, N]`` output Y; rows int64)
    plus the bias (per column), then rectified, then plus the residual (same layout as Y):
    one rounding, one store."""
    col_ok = cols < N
    if HAS_BIAS:
        acc += tl.load(B + cols, mask=col_ok, other=0.0).to(tl.float32)[None, :]
    if RELU:
        acc = tl.maximum(acc, 0.0)
    offsets = rows[:, None] * N + cols[None, :]
    mask = (rows < M)[:, None] & col_ok[None, :]
    if HAS_RESIDUAL:
        acc += tl.load(RESIDUAL + offsets, mask=mask, other=0.0).to(tl.float32)
    tl.store(Y + offsets, acc.to(Y.dtype.element_ty), mask=mask)


def norm_forward(rows: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float):
    """ATen's layer norm of ``[M, K]`` rows at float32, as the kernels' prologue computes it:
    (the float32 rows, the normalised rows, mean, rstd) for :func:`norm_backward`."""
    stats_input = rows.float()
    normed, mean, rstd = torch.ops.aten.native_layer_norm(stats_input, [rows.shape[-1]], weight.float(),
                                                          bias.float(), eps)
    return stats_input, normed, mean, rstd


def norm_backward(d_normed: torch.Tensor, stats_input: torch.Tensor, mean: torch.Tensor, rstd: torch.Tensor,
                  weight: torch.Tensor, bias: torch.Tensor):
    """(dx in float32, dweight, dbias in their dtypes) of :func:`norm_forward`."""
    dx, d_weight, d_bias = torch.ops.aten.native_layer_norm_backward(
        d_normed.float(), stats_input, [stats_input.shape[-1]], mean, rstd, weight.float(), bias.float(),
        [True, True, True])
    return dx, d_weight.to(weight.dtype), d_bias.to(bias.dtype)


def normalised(x: torch.Tensor, norm_weight, norm_bias, eps: float, dtype: torch.dtype) -> torch.Tensor:
    """x through our layer norm kernel into the product's ``dtype`` (where a route leaves the
    fused kernel for cuBLAS), or x itself without a norm."""
    if norm_weight is None:
        return x
    return layer_norm_triton.layer_norm(x, norm_weight, norm_bias, eps=eps, out_dtype=dtype)


def normalised_unsupported(x: torch.Tensor, norm_weight, norm_bias, eps: float, dtype: torch.dtype):
    """Why :func:`normalised` cannot serve x (the layer norm kernel's reason), or None."""
    if norm_weight is None:
        return None
    return layer_norm_triton.unsupported(x, norm_weight, norm_bias, eps=eps, out_dtype=dtype)
