"""Triton backend of ``linear``: whole normalised rows in registers, every output column block
from them, the bias and the residual in the epilogue.

Forward (``_linear_fwd_kernel``): a program takes ``BLOCK_M`` rows of x with all ``K ≤
BLOCK_K`` input channels, computes their layer norm in float32 (the statistics of the row in
registers, as ``aau_kernels.layer_norm`` does) and rounds it once to the product's dtype; then
for each block of ``BLOCK_N`` output columns it multiplies that tile by the ``[K, BLOCK_N]``
weight slice (L2-resident: every program reads the same weights), adds the bias and the
residual in float32 and stores once. x is read once from memory and the output written once:
the floor of a memory-bound Linear, with the norm and the add for free.
Backward: ATen's matmuls and layer norm backward (cuBLAS), the norm's output recomputed from x
(only x is saved, not that product-sized tensor).
Wider rows, whose tile would hold fewer than ``MIN_FUSED_ROWS`` rows, take our layer norm
kernel, then cuBLAS, then the add (the torch backend's product and add).
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
import triton
import triton.language as tl

from .. import dispatch
from ..matmul_common import (bias_relu_residual_store, dot_width, norm_backward, norm_forward, normalised,
                             normalised_unsupported, product_rows)
from ..triton_common import FusedOp, call_backward, interpreting, on_device_of
from . import reference

INTERPRETING = interpreting()
# Half-precision elements of a program's x tile and of a weight slice (padded input channels ×
# rows or output columns; float32 products take half as many), at least 16 rows and columns
# (tl.dot's smallest tile). 64 rows and 32 columns a dot, timed at level 0's [LN + qkv] then
# [proj + residual] (bench/tune.py, H100, 2026-12-24: 1.20× the untimed 128 rows, 64 columns).
TILE_ELEMS = 8192
BLOCK_ROWS = 64
BLOCK_COLUMNS = 32
NUM_WARPS = 8
# Rows too wide for this many in a tile go to cuBLAS: at 192 to 768 input features (16 or 32
# rows, 16 columns a dot) the fused kernel ran 1.3–10× slower than our norm then cuBLAS in bf16,
# at 48 and 96 (then 128 and 64 rows) 1.1–2.7× faster (bench/linear.py, H100, 2026-12-24).
MIN_FUSED_ROWS = 64


@triton.jit
def _linear_fwd_kernel(X, NORM_W, NORM_B, W, B, RESIDUAL, Y, M, K, N, eps,
                       NORM: tl.constexpr, HAS_BIAS: tl.constexpr, HAS_RESIDUAL: tl.constexpr,
                       PRECISION: tl.constexpr, UPCAST: tl.constexpr,
                       BLOCK_M: tl.constexpr, BLOCK_K: tl.constexpr, BLOCK_N: tl.constexpr):
    rows = (tl.program_id(0) * BLOCK_M + tl.arange(0, BLOCK_M)).to(tl.int64)
    ks = tl.arange(0, BLOCK_K)
    k_ok = ks < K
    x = product_rows(X, W, NORM_W, NORM_B, rows, ks, M, K, eps, NORM, UPCAST)
    for n0 in tl.range(0, N, BLOCK_N):
        cols = n0 + tl.arange(0, BLOCK_N)
        n_ok = cols < N
        w = tl.load(W + cols[None, :] * K + ks[:, None], mask=k_ok[:, None] & n_ok[None, :], other=0.0)
        if UPCAST:
            w = w.to(tl.float32)
        acc = tl.dot(x, w, input_precision=PRECISION)
        bias_relu_residual_store(acc, Y, B, RESIDUAL, rows, cols, M, N, HAS_BIAS, False, HAS_RESIDUAL)


def _empty(shape, dtype, device) -> torch.Tensor:
    """The output buffer (tests replace this to poison it with NaN)."""
    return torch.empty(shape, dtype=dtype, device=device)


def _rows_that_fit(k: int, dtype: torch.dtype) -> int:
    return TILE_ELEMS * 2 // (dot_width(k) * dtype.itemsize)


def fuses(k: int, dtype: torch.dtype) -> bool:
    """Whether rows of ``k`` input features run in the fused kernel (else the norm, then cuBLAS)."""
    return _rows_that_fit(k, dtype) >= MIN_FUSED_ROWS


def _blocks(k: int, n: int, dtype: torch.dtype) -> tuple[int, int, int]:
    """(BLOCK_M, BLOCK_K, BLOCK_N) for products in ``dtype``."""
    fits = _rows_that_fit(k, dtype)
    return max(16, min(BLOCK_ROWS, fits)), dot_width(k), max(16, min(BLOCK_COLUMNS, fits, triton.next_power_of_2(n)))


def _output_dtype(weight: torch.Tensor, residual: Optional[torch.Tensor]) -> torch.dtype:
    return weight.dtype if residual is None else torch.promote_types(weight.dtype, residual.dtype)


def _forward(x, weight, bias, norm_weight, norm_bias, residual, eps: float):
    k, n = x.shape[-1], weight.shape[0]
    rows = x.reshape(-1, k).contiguous()
    m = rows.shape[0]
    y = _empty((m, n), _output_dtype(weight, residual), x.device)
    if residual is not None:
        residual = residual.reshape(m, n).contiguous()
    block_m, block_k, block_n = _blocks(k, n, weight.dtype)
    # float32 follows cuBLAS's TF32 setting; for half inputs "tf32" is ignored.
    ieee = INTERPRETING or (weight.dtype == torch.float32 and not torch.backends.cuda.matmul.allow_tf32)
    with on_device_of(x):
        _linear_fwd_kernel[(triton.cdiv(m, block_m),)](
            rows, *(None if t is None else t.contiguous() for t in (norm_weight, norm_bias, weight, bias)), residual, y,
            m, k, n, eps,
            NORM=norm_weight is not None, HAS_BIAS=bias is not None, HAS_RESIDUAL=residual is not None,
            PRECISION="ieee" if ieee else "tf32", UPCAST=INTERPRETING,
            BLOCK_M=block_m, BLOCK_K=block_k, BLOCK_N=block_n, num_warps=NUM_WARPS)
    return y.view(*x.shape[:-1], n)


@torch.library.custom_op("aau_kernels::linear_triton", mutates_args=())
def linear_op(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor],
              norm_weight: Optional[torch.Tensor], norm_bias: Optional[torch.Tensor],
              residual: Optional[torch.Tensor], eps: float) -> torch.Tensor:
    return _forward(x, weight, bias, norm_weight, norm_bias, residual, eps)


@linear_op.register_fake
def _(x, weight, bias, norm_weight, norm_bias, residual, eps):
    return x.new_empty((*x.shape[:-1], weight.shape[0]), dtype=_output_dtype(weight, residual))


def _backward(grad: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, norm_weight: Optional[torch.Tensor],
              norm_bias: Optional[torch.Tensor], eps: float) -> list[torch.Tensor]:
    """[dx, dweight, dbias] and, with the norm, [dnorm_weight, dnorm_bias]: the product's
    gradients in its dtype (float32 accumulation), the norm's through ATen's backward."""
    k = x.shape[-1]
    rows, grad = x.reshape(-1, k), grad.reshape(-1, weight.shape[0]).to(weight.dtype)
    if norm_weight is not None:
        stats_input, normed, mean, rstd = norm_forward(rows, norm_weight, norm_bias, eps)
        product_input = normed.to(weight.dtype)
    else:
        product_input = rows
    d_input = grad @ weight
    d_weight = grad.t() @ product_input
    d_bias = grad.float().sum(0).to(weight.dtype)
    if norm_weight is None:
        return [d_input.view(x.shape).to(x.dtype), d_weight, d_bias]
    dx, d_norm_weight, d_norm_bias = norm_backward(d_input, stats_input, mean, rstd, norm_weight, norm_bias)
    return [dx.view(x.shape).to(x.dtype), d_weight, d_bias, d_norm_weight, d_norm_bias]


linear_bwd_op = torch.library.custom_op("aau_kernels::linear_triton_bwd", mutates_args=())(_backward)


@linear_bwd_op.register_fake
def _(grad, x, weight, norm_weight, norm_bias, eps):
    out = [x.new_empty(x.shape), torch.empty_like(weight), weight.new_empty((weight.shape[0],))]
    if norm_weight is not None:
        out += [torch.empty_like(norm_weight), torch.empty_like(norm_bias)]
    return out


def _setup_context(ctx, inputs, output):
    x, weight, bias, norm_weight, norm_bias, residual, eps = inputs
    ctx.save_for_backward(x, weight, norm_weight, norm_bias)
    ctx.eps = eps
    ctx.bias_dtype = None if bias is None else bias.dtype
    ctx.residual_dtype = None if residual is None else residual.dtype


def _autograd_backward(ctx, grad):
    x, weight, norm_weight, norm_bias = ctx.saved_tensors
    dx, d_weight, d_bias, *d_norm = call_backward(linear_bwd_op, _backward, grad, x, weight, norm_weight, norm_bias,
                                                  ctx.eps)
    d_norm_weight, d_norm_bias = d_norm or (None, None)
    d_bias = None if ctx.bias_dtype is None else d_bias.to(ctx.bias_dtype)
    d_residual = None if ctx.residual_dtype is None else grad.to(ctx.residual_dtype)
    return dx, d_weight, d_bias, d_norm_weight, d_norm_bias, d_residual, None


_linear = FusedOp("LinearTriton", linear_op, _forward, _setup_context, _autograd_backward)


def linear(x, weight, bias, norm_weight, norm_bias, residual, *, eps: float) -> torch.Tensor:
    if fuses(x.shape[-1], weight.dtype):
        return _linear(x, weight, bias, norm_weight, norm_bias, residual, eps)
    return reference.linear(normalised(x, norm_weight, norm_bias, eps, weight.dtype), weight, bias, None, None,
                            residual, eps=eps)


def unsupported(x, weight, bias, norm_weight, norm_bias, residual, *, eps: float) -> Optional[str]:
    if x.device.type != "cuda" and not INTERPRETING:
        return f"{x.device.type} tensors need TRITON_INTERPRET=1"
    tensors = [t for t in (x, weight, bias, norm_weight, norm_bias, residual) if t is not None]
    if any(t.dtype == torch.float64 for t in tensors):
        return "float64 (float32, float16, bfloat16 only)"
    if not fuses(x.shape[-1], weight.dtype):
        return normalised_unsupported(x, norm_weight, norm_bias, eps, weight.dtype)
    if max(x.numel(), x.numel() // x.shape[-1] * weight.shape[0]) >= 2 ** 31:
        return "tensors of 2**31 elements or more"
    return None


dispatch.register("linear", "triton", linear, unsupported)
