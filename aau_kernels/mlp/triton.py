"""Triton backend of ``mlp``: both products of a token tile in one program, the hidden kept in registers.

Forward (``_mlp_fwd_kernel``): a program takes ``BLOCK_M`` consecutive tokens × all channels.
It loads the tokens' input rows once, then walks the hidden units ``BLOCK_H`` at a time: the
first product with those rows of w1 (float32 accumulator), bias and erf-GELU in float32, the
hidden chunk rounded to the product dtype and multiplied straight into the ``[BLOCK_M, O]``
float32 accumulator of the second product with those columns of w2. The hidden never reaches
memory. Then the second bias, the residual, one store. Channels are padded to powers of two
≥ 16 in registers only (masked loads); the hidden needs no padding (its last chunk is masked).
Backward: ATen's matmuls (cuBLAS) on the hidden recomputed from x, so only x is kept.
Wider layers (more than ``FUSED_CHANNELS`` padded input or output channels: the model's levels
2 and 3) take our layer norm kernel, then the torch backend's cuBLAS products: there the fused
tile holds too few tokens for the tensor cores.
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
# (widest padded channels, tokens a program, hidden units a chunk, warps, pipeline stages) for
# half and for float32 products: the input tile and the output accumulator a program holds grow
# with the channels, and float32 tiles take twice the registers (and IEEE products run on the
# FMA units). Level 0's half entry was timed (bench/tune.py, H100, 2026-12-24: 1.18× the
# untimed 64 / 64 / 4 / 2); the others are chosen by sm_90 register counts only (bench/sm90.py).
LAUNCH = {
    "half": ((64, 64, 32, 4, 1), (128, 64, 32, 8, 2)),
    "float32": ((128, 32, 16, 4, 2),),
}
# Past 128 padded channels the fused kernel ran 1.4–2.5× slower than cuBLAS in bf16 at the
# model's levels 2 and 3 (bench/mlp.py, H100, 2026-12-24; 1.1–2.4× faster at levels 0 and 1).
FUSED_CHANNELS = 128


@triton.jit
def _mlp_fwd_kernel(X, W1, B1, W2, B2, NORM_W, NORM_B, RESIDUAL, Y, M, C, H, O, eps,
                    HAS_B1: tl.constexpr, HAS_B2: tl.constexpr, NORM: tl.constexpr, HAS_RESIDUAL: tl.constexpr,
                    PRECISION: tl.constexpr, UPCAST: tl.constexpr,
                    BLOCK_M: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_O: tl.constexpr):
    rows = (tl.program_id(0) * BLOCK_M + tl.arange(0, BLOCK_M)).to(tl.int64)
    cin = tl.arange(0, BLOCK_C)
    cout = tl.arange(0, BLOCK_O)
    cin_ok, cout_ok = cin < C, cout < O
    x = product_rows(X, W1, NORM_W, NORM_B, rows, cin, M, C, eps, NORM, UPCAST)
    acc = tl.zeros([BLOCK_M, BLOCK_O], tl.float32)
    for start in range(0, H, BLOCK_H):
        hid = start + tl.arange(0, BLOCK_H)
        hid_ok = hid < H
        # w1[hid, :]^T as [C, BLOCK_H]: the first product's chunk of hidden units.
        w1 = tl.load(W1 + hid[None, :] * C + cin[:, None], mask=cin_ok[:, None] & hid_ok[None, :], other=0.0)
        if UPCAST:
            w1 = w1.to(tl.float32)
        pre = tl.dot(x, w1, input_precision=PRECISION)
        if HAS_B1:
            pre += tl.load(B1 + hid, mask=hid_ok, other=0.0).to(tl.float32)[None, :]
        # Exact GELU in float32; masked units are 0 and stay 0. Rounded as the second product's input.
        hidden = (0.5 * pre * (1.0 + tl.math.erf(pre * 0.7071067811865476))).to(W1.dtype.element_ty)
        # w2[:, hid]^T as [BLOCK_H, O].
        w2 = tl.load(W2 + cout[None, :] * H + hid[:, None], mask=hid_ok[:, None] & cout_ok[None, :], other=0.0)
        if UPCAST:
            hidden, w2 = hidden.to(tl.float32), w2.to(tl.float32)
        acc = tl.dot(hidden, w2, acc, input_precision=PRECISION)
    bias_relu_residual_store(acc, Y, B2, RESIDUAL, rows, cout, M, O, HAS_B2, False, HAS_RESIDUAL)


def _empty(shape, dtype, device) -> torch.Tensor:
    """The output buffer (tests replace this to poison it with NaN)."""
    return torch.empty(shape, dtype=dtype, device=device)


def _cast(t: Optional[torch.Tensor], dtype: torch.dtype) -> Optional[torch.Tensor]:
    return None if t is None else t.to(dtype).contiguous()


def _out_dtype(residual: Optional[torch.Tensor], dtype: torch.dtype) -> torch.dtype:
    return dtype if residual is None else torch.promote_types(residual.dtype, dtype)


def _forward(x, w1, b1, w2, b2, norm_weight, norm_bias, residual, eps: float, dtype: torch.dtype):
    c, h, o = x.shape[-1], w1.shape[0], w2.shape[0]
    rows = x.reshape(-1, c)  # normalised in the kernel from x's own dtype, else read in the product dtype
    rows = (rows if norm_weight is not None else rows.to(dtype)).contiguous()
    m = rows.shape[0]
    if residual is not None:
        residual = residual.reshape(m, o).contiguous()
    y = _empty((m, o), _out_dtype(residual, dtype), x.device)
    block_c, block_o = dot_width(c), dot_width(o)
    # float32 follows cuBLAS's TF32 setting (nn.Linear's); for half inputs "tf32" is ignored.
    ieee = dtype == torch.float32 and not torch.backends.cuda.matmul.allow_tf32
    table = LAUNCH["float32" if dtype == torch.float32 else "half"]
    block_m, block_h, warps, stages = next(settings for width, *settings in table if max(block_c, block_o) <= width)
    with on_device_of(x):
        _mlp_fwd_kernel[(triton.cdiv(m, block_m),)](
            rows, _cast(w1, dtype), _cast(b1, dtype), _cast(w2, dtype), _cast(b2, dtype),
            *(None if t is None else t.contiguous() for t in (norm_weight, norm_bias)), residual, y, m, c, h, o, eps,
            HAS_B1=b1 is not None, HAS_B2=b2 is not None, NORM=norm_weight is not None,
            HAS_RESIDUAL=residual is not None,
            PRECISION="ieee" if ieee or INTERPRETING else "tf32", UPCAST=INTERPRETING,
            BLOCK_M=block_m, BLOCK_C=block_c, BLOCK_H=block_h, BLOCK_O=block_o, num_warps=warps, num_stages=stages)
    return y.view(*x.shape[:-1], o)


@torch.library.custom_op("aau_kernels::mlp_triton", mutates_args=())
def mlp_op(x: torch.Tensor, w1: torch.Tensor, b1: Optional[torch.Tensor], w2: torch.Tensor, b2: Optional[torch.Tensor],
           norm_weight: Optional[torch.Tensor], norm_bias: Optional[torch.Tensor], residual: Optional[torch.Tensor],
           eps: float, dtype: torch.dtype) -> torch.Tensor:
    return _forward(x, w1, b1, w2, b2, norm_weight, norm_bias, residual, eps, dtype)


@mlp_op.register_fake
def _(x, w1, b1, w2, b2, norm_weight, norm_bias, residual, eps, dtype):
    return x.new_empty((*x.shape[:-1], w2.shape[0]), dtype=_out_dtype(residual, dtype))


def _mlp_backward(grad: torch.Tensor, x: torch.Tensor, w1: torch.Tensor, b1: Optional[torch.Tensor], w2: torch.Tensor,
                  b2: Optional[torch.Tensor], dtype: torch.dtype
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(dx, dw1, db1, dw2, db2) of the two Linears and the GELU, from the hidden recomputed in
    the product dtype as the torch backend computes it: dx in x's dtype, the rest in the
    weights' (db1, db2 also where the biases are None)."""
    c, o = x.shape[-1], w2.shape[0]
    with torch.autocast(x.device.type, enabled=False):  # products in ``dtype``, whatever the caller's autocast
        rows, w1c, w2c = x.reshape(-1, c).to(dtype), w1.to(dtype), w2.to(dtype)
        g = grad.reshape(-1, o).to(dtype)
        pre = F.linear(rows, w1c, None if b1 is None else b1.to(dtype))
        dw2, db2 = g.t() @ F.gelu(pre), g.sum(0, dtype=torch.float32)
        dpre = torch.ops.aten.gelu_backward(g @ w2c, pre)
        dx, dw1, db1 = dpre @ w1c, dpre.t() @ rows, dpre.sum(0, dtype=torch.float32)
    return dx.view(x.shape).to(x.dtype), dw1.to(w1.dtype), db1.to(w1.dtype), dw2.to(w2.dtype), db2.to(w2.dtype)


def _backward(grad: torch.Tensor, x: torch.Tensor, w1: torch.Tensor, b1: Optional[torch.Tensor], w2: torch.Tensor,
              b2: Optional[torch.Tensor], norm_weight: Optional[torch.Tensor], norm_bias: Optional[torch.Tensor],
              eps: float, dtype: torch.dtype) -> list[torch.Tensor]:
    """[dx, dw1, db1, dw2, db2] and, with the norm, [dnorm_weight, dnorm_bias]: the norm
    recomputed from x in float32 (ATen's), the products' gradients from its output."""
    if norm_weight is None:
        return list(_mlp_backward(grad, x, w1, b1, w2, b2, dtype))
    stats_input, normed, mean, rstd = norm_forward(x.reshape(-1, x.shape[-1]), norm_weight, norm_bias, eps)
    d_normed, *d_params = _mlp_backward(grad, normed.to(dtype).view(x.shape), w1, b1, w2, b2, dtype)
    dx, d_norm_weight, d_norm_bias = norm_backward(d_normed.reshape(stats_input.shape), stats_input, mean, rstd,
                                                   norm_weight, norm_bias)
    return [dx.view(x.shape).to(x.dtype), *d_params, d_norm_weight, d_norm_bias]


mlp_bwd_op = torch.library.custom_op("aau_kernels::mlp_triton_bwd", mutates_args=())(_backward)


@mlp_bwd_op.register_fake
def _(grad, x, w1, b1, w2, b2, norm_weight, norm_bias, eps, dtype):
    out = [x.new_empty(x.shape), torch.empty_like(w1), w1.new_empty((w1.shape[0],)), torch.empty_like(w2),
           w2.new_empty((w2.shape[0],))]
    if norm_weight is not None:
        out += [torch.empty_like(norm_weight), torch.empty_like(norm_bias)]
    return out


def _setup_context(ctx, inputs, output):
    x, w1, b1, w2, b2, norm_weight, norm_bias, residual, eps, dtype = inputs
    ctx.save_for_backward(x, w1, b1, w2, b2, norm_weight, norm_bias)
    ctx.eps, ctx.dtype = eps, dtype
    ctx.residual_dtype = None if residual is None else residual.dtype


def _autograd_backward(ctx, grad):
    x, w1, b1, w2, b2, norm_weight, norm_bias = ctx.saved_tensors
    dx, dw1, db1, dw2, db2, *d_norm = call_backward(mlp_bwd_op, _backward, grad, x, w1, b1, w2, b2, norm_weight,
                                                    norm_bias, ctx.eps, ctx.dtype)
    d_norm_weight, d_norm_bias = d_norm or (None, None)
    dresidual = None if ctx.residual_dtype is None else grad.to(ctx.residual_dtype)
    return (dx, dw1, None if b1 is None else db1, dw2, None if b2 is None else db2, d_norm_weight, d_norm_bias,
            dresidual, None, None)


_mlp = FusedOp("MlpTriton", mlp_op, _forward, _setup_context, _autograd_backward)


def fuses(channels: int, out_channels: int) -> bool:
    """Whether a layer of these widths runs in the fused kernel (else the norm, then cuBLAS)."""
    return max(dot_width(channels), dot_width(out_channels)) <= FUSED_CHANNELS


def mlp(x, w1, b1, w2, b2, norm_weight, norm_bias, residual, *, eps: float, dtype: torch.dtype,
        recompute: bool) -> torch.Tensor:
    if fuses(x.shape[-1], w2.shape[0]):
        # the backward recomputes the hidden (and the norm) in any case
        return _mlp(x, w1, b1, w2, b2, norm_weight, norm_bias, residual, eps, dtype)
    return reference.mlp(normalised(x, norm_weight, norm_bias, eps, dtype), w1, b1, w2, b2, None, None, residual,
                         eps=eps, dtype=dtype, recompute=recompute)


def unsupported(x, w1, b1, w2, b2, norm_weight, norm_bias, residual, *, eps: float, dtype: torch.dtype,
                recompute: bool) -> Optional[str]:
    if x.device.type != "cuda" and not INTERPRETING:
        return f"{x.device.type} tensors need TRITON_INTERPRET=1"
    if torch.float64 in (dtype, None if residual is None else residual.dtype):
        return "float64 (float32, float16, bfloat16 only)"
    if not fuses(x.shape[-1], w2.shape[0]):
        return normalised_unsupported(x, norm_weight, norm_bias, eps, dtype)
    if max(w1.numel(), w2.numel()) >= 2 ** 31:
        return "weights of 2**31 elements or more"
    return None


dispatch.register("mlp", "triton", mlp, unsupported)
