"""What the Triton matmul kernels (``linear``, ``mlp``, ``conv3x3``) share: the epilogue."""
from __future__ import annotations

import triton
import triton.language as tl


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
