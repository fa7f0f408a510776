"""Triton backend of ``layer_norm`` and ``add_layer_norm``: a tile of whole rows per program,
float32 statistics.

Forward (``_layer_norm_fwd_kernel``): each program normalises ``BLOCK_M`` rows of ``C ≤
BLOCK_C`` channels held in registers, and saves each row's mean and 1/std for the backward.
With ``HAS_RESIDUAL`` it first adds the residual, stores the total in its dtype and normalises
that rounded total (what a separate add and layer norm give, without re-reading the sum).
Backward (``_layer_norm_bwd_kernel``): with x̂ = (x − mean)·rstd and g = dy·weight,
``dx = rstd · (g − mean_c(g) − x̂ · mean_c(g·x̂))``, plus, with ``HAS_DTOTAL``, the gradient
the add's total received from its other uses (so the add's backward is this one kernel, from
the saved total alone); a fixed number of programs walk the row tiles, each summing ``dy·x̂``
and ``dy`` over its rows in registers (the weight and bias gradients), written once per
program and summed by ``torch.sum`` (deterministic, no atomics).
"""
from __future__ import annotations

from typing import Optional

import torch
import triton
import triton.language as tl

from .. import dispatch
from ..triton_common import FusedOp, call_backward, interpreting, on_device_of

INTERPRETING = interpreting()
# Elements of one tile (rows × padded channels): 4096 is 16 float32 values a thread at 8 warps;
# a row wider than that is a tile of its own, up to 32 values a thread.
TILE_ELEMS = 4096
NUM_WARPS = 8
MAX_CHANNELS = 8192
# Backward programs per SM: enough to cover memory latency, few weight-gradient partials.
BACKWARD_PROGRAMS_PER_SM = 4
INTERPRETER_PROGRAMS = 2


@triton.jit
def normalise_rows(x, cols, C, W, B, eps):
    """The layer norm of a float32 tile of rows ``x`` [rows, BLOCK_C] whose columns ``cols`` ≥ C
    are padding, with each row's mean and 1/std. Also the prologue of the fused linears."""
    col_ok = cols < C
    mean = tl.sum(x, 1) / C
    centred = tl.where(col_ok[None, :], x - mean[:, None], 0.0)
    rstd = 1.0 / tl.sqrt(tl.sum(centred * centred, 1) / C + eps)
    w = tl.load(W + cols, mask=col_ok, other=0.0).to(tl.float32)
    b = tl.load(B + cols, mask=col_ok, other=0.0).to(tl.float32)
    return centred * rstd[:, None] * w[None, :] + b[None, :], mean, rstd


@triton.jit
def _layer_norm_fwd_kernel(X, RESIDUAL, TOTAL, W, B, Y, MEAN, RSTD, M, C, eps,
                           HAS_RESIDUAL: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_C: tl.constexpr):
    rows = tl.program_id(0) * BLOCK_M + tl.arange(0, BLOCK_M)
    cols = tl.arange(0, BLOCK_C)
    row_ok, col_ok = rows < M, cols < C
    mask = row_ok[:, None] & col_ok[None, :]
    offsets = rows.to(tl.int64)[:, None] * C + cols[None, :]
    x = tl.load(X + offsets, mask=mask, other=0.0).to(tl.float32)
    if HAS_RESIDUAL:
        # torch's add: float32 sum rounded once to the total's dtype; the statistics are of that rounded total.
        total = (x + tl.load(RESIDUAL + offsets, mask=mask, other=0.0).to(tl.float32)).to(TOTAL.dtype.element_ty)
        tl.store(TOTAL + offsets, total, mask=mask)
        x = total.to(tl.float32)
    y, mean, rstd = normalise_rows(x, cols, C, W, B, eps)
    tl.store(Y + offsets, y.to(Y.dtype.element_ty), mask=mask)
    tl.store(MEAN + rows, mean, mask=row_ok)
    tl.store(RSTD + rows, rstd, mask=row_ok)


@triton.jit
def _layer_norm_bwd_kernel(X, W, DY, DTOTAL, MEAN, RSTD, DX, DW_PARTS, DB_PARTS, M, C, n_tiles,
                           HAS_DTOTAL: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_C: tl.constexpr):
    pid = tl.program_id(0)
    cols = tl.arange(0, BLOCK_C)
    col_ok = cols < C
    w = tl.load(W + cols, mask=col_ok, other=0.0).to(tl.float32)
    dw = tl.zeros([BLOCK_C], tl.float32)
    db = tl.zeros([BLOCK_C], tl.float32)
    for tile in range(pid, n_tiles, tl.num_programs(0)):
        rows = tile * BLOCK_M + tl.arange(0, BLOCK_M)
        row_ok = rows < M
        mask = row_ok[:, None] & col_ok[None, :]
        offsets = rows.to(tl.int64)[:, None] * C + cols[None, :]
        x = tl.load(X + offsets, mask=mask, other=0.0).to(tl.float32)
        dy = tl.load(DY + offsets, mask=mask, other=0.0).to(tl.float32)
        mean = tl.load(MEAN + rows, mask=row_ok, other=0.0)
        rstd = tl.load(RSTD + rows, mask=row_ok, other=0.0)
        x_hat = tl.where(mask, (x - mean[:, None]) * rstd[:, None], 0.0)
        g = dy * w[None, :]
        mean_g = tl.sum(g, 1) / C
        mean_gx = tl.sum(g * x_hat, 1) / C
        dx = (g - mean_g[:, None] - x_hat * mean_gx[:, None]) * rstd[:, None]
        if HAS_DTOTAL:  # x is the add's total: the gradient of its other uses joins dx before one rounding
            dx += tl.load(DTOTAL + offsets, mask=mask, other=0.0).to(tl.float32)
        tl.store(DX + offsets, dx.to(DX.dtype.element_ty), mask=mask)
        dw += tl.sum(dy * x_hat, 0)
        db += tl.sum(dy, 0)
    tl.store(DW_PARTS + pid * C + cols, dw, mask=col_ok)
    tl.store(DB_PARTS + pid * C + cols, db, mask=col_ok)


def _empty(shape, dtype, device) -> torch.Tensor:
    """Every buffer the kernels write (tests replace this to poison them with NaN)."""
    return torch.empty(shape, dtype=dtype, device=device)


def _tile(c: int) -> tuple[int, int]:
    """(rows a tile, padded channels)."""
    block_c = triton.next_power_of_2(c)
    return max(1, TILE_ELEMS // block_c), block_c


def _as_rows(t: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
    """``[M, C]`` at unit strides (the kernels' layout), or None."""
    return None if t is None else t.reshape(-1, t.shape[-1]).contiguous()


def _add_forward(x, residual, weight, bias, eps: float, out_dtype: torch.dtype):
    """(total, y, mean, rstd): y normalises total = x + residual; without a residual (None) y
    normalises x and total is None."""
    c = x.shape[-1]
    rows, residual_rows = _as_rows(x), _as_rows(residual)
    weight, bias = weight.contiguous(), bias.contiguous()  # the kernels read them at unit stride
    m = rows.shape[0]
    total = None if residual is None else _empty((m, c), torch.promote_types(x.dtype, residual.dtype), x.device)
    y = _empty((m, c), out_dtype, x.device)
    mean, rstd = (_empty((m,), torch.float32, x.device) for _ in range(2))
    block_m, block_c = _tile(c)
    with on_device_of(x):
        _layer_norm_fwd_kernel[(triton.cdiv(m, block_m),)](
            rows, residual_rows, total, weight, bias, y, mean, rstd, m, c, eps,
            HAS_RESIDUAL=residual is not None, BLOCK_M=block_m, BLOCK_C=block_c, num_warps=NUM_WARPS)
    return None if total is None else total.view(x.shape), y.view(x.shape), mean, rstd


def _forward(x, weight, bias, eps: float, out_dtype: torch.dtype):
    """(y, mean, rstd) of a plain layer norm."""
    return _add_forward(x, None, weight, bias, eps, out_dtype)[1:]


def _backward(grad_y, x, weight, mean, rstd, grad_total=None):
    """(dx, dweight, dbias); ``grad_total``: the gradient x (then the add's total) received from
    its other uses, added to dx."""
    c = x.shape[-1]
    rows, dy, d_total = _as_rows(x), _as_rows(grad_y), _as_rows(grad_total)
    weight = weight.contiguous()
    m = rows.shape[0]
    block_m, block_c = _tile(c)
    n_tiles = triton.cdiv(m, block_m)
    if INTERPRETING:
        programs = min(n_tiles, INTERPRETER_PROGRAMS)
    else:
        programs = min(n_tiles, BACKWARD_PROGRAMS_PER_SM * torch.cuda.get_device_properties(x.device).multi_processor_count)
    dx = _empty((m, c), x.dtype, x.device)
    dw_parts, db_parts = (_empty((programs, c), torch.float32, x.device) for _ in range(2))
    _layer_norm_bwd_kernel[(programs,)](
        rows, weight, dy, d_total, mean, rstd, dx, dw_parts, db_parts, m, c, n_tiles,
        HAS_DTOTAL=grad_total is not None, BLOCK_M=block_m, BLOCK_C=block_c, num_warps=NUM_WARPS)
    return dx.view(x.shape), dw_parts.sum(0).to(weight.dtype), db_parts.sum(0).to(weight.dtype)


@torch.library.custom_op("aau_kernels::layer_norm_triton", mutates_args=())
def layer_norm_op(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float,
                  out_dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return _forward(x, weight, bias, eps, out_dtype)


def _stats_like(x: torch.Tensor) -> torch.Tensor:
    """The fake of a per-row statistic (mean, rstd)."""
    return x.new_empty((x.numel() // x.shape[-1],), dtype=torch.float32)


@layer_norm_op.register_fake
def _(x, weight, bias, eps, out_dtype):
    return x.new_empty(x.shape, dtype=out_dtype), _stats_like(x), _stats_like(x)


@torch.library.custom_op("aau_kernels::add_layer_norm_triton", mutates_args=())
def add_layer_norm_op(x: torch.Tensor, residual: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                      eps: float, out_dtype: torch.dtype
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    return _add_forward(x, residual, weight, bias, eps, out_dtype)


@add_layer_norm_op.register_fake
def _(x, residual, weight, bias, eps, out_dtype):
    total = x.new_empty(x.shape, dtype=torch.promote_types(x.dtype, residual.dtype))
    return total, x.new_empty(x.shape, dtype=out_dtype), _stats_like(x), _stats_like(x)


def _backward_on_device(grad_y: torch.Tensor, x: torch.Tensor, weight: torch.Tensor, mean: torch.Tensor,
                        rstd: torch.Tensor, grad_total: Optional[torch.Tensor] = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    with on_device_of(x):
        return _backward(grad_y, x, weight, mean, rstd, grad_total)


layer_norm_bwd_op = torch.library.custom_op("aau_kernels::layer_norm_triton_bwd", mutates_args=())(_backward_on_device)


@layer_norm_bwd_op.register_fake
def _(grad_y, x, weight, mean, rstd, grad_total=None):
    return x.new_empty(x.shape), weight.new_empty(weight.shape), weight.new_empty(weight.shape)


def _setup_context(ctx, inputs, output):
    x, weight, _, _, _ = inputs
    _, mean, rstd = output
    ctx.save_for_backward(x, weight, mean, rstd)


def _autograd_backward(ctx, grad_y, _grad_mean, _grad_rstd):
    x, weight, mean, rstd = ctx.saved_tensors
    dx, dweight, dbias = call_backward(layer_norm_bwd_op, _backward_on_device, grad_y, x, weight, mean, rstd)
    return dx, dweight, dbias, None, None


def _add_setup_context(ctx, inputs, output):
    x, residual, weight, _, _, _ = inputs
    total, _, mean, rstd = output
    ctx.save_for_backward(total, weight, mean, rstd)  # the total only: x and residual may be freed
    ctx.input_dtypes = x.dtype, residual.dtype


def _add_autograd_backward(ctx, grad_total, grad_y, _grad_mean, _grad_rstd):
    total, weight, mean, rstd = ctx.saved_tensors
    d_total, dweight, dbias = call_backward(layer_norm_bwd_op, _backward_on_device,
                                            grad_y, total, weight, mean, rstd, grad_total)
    x_dtype, residual_dtype = ctx.input_dtypes
    return d_total.to(x_dtype), d_total.to(residual_dtype), dweight, dbias, None, None


_layer_norm = FusedOp("LayerNormTriton", layer_norm_op, _forward, _setup_context, _autograd_backward)
_add_layer_norm = FusedOp("AddLayerNormTriton", add_layer_norm_op, _add_forward, _add_setup_context,
                          _add_autograd_backward)


def layer_norm(x, weight, bias, *, eps: float, out_dtype: torch.dtype) -> torch.Tensor:
    return _layer_norm(x, weight, bias, eps, out_dtype)[0]


def add_layer_norm(x, residual, weight, bias, *, eps: float, out_dtype: torch.dtype):
    total, y, _, _ = _add_layer_norm(x, residual, weight, bias, eps, out_dtype)
    return total, y


def unsupported(x, *tensors, eps: float, out_dtype: torch.dtype) -> Optional[str]:
    """For both ops (``tensors``: weight and bias, after the residual for ``add_layer_norm``)."""
    if x.device.type != "cuda" and not INTERPRETING:
        return f"{x.device.type} tensors need TRITON_INTERPRET=1"
    if torch.float64 in (out_dtype, x.dtype, *(t.dtype for t in tensors)):
        return "float64 (float32, float16, bfloat16 only)"
    if x.shape[-1] > MAX_CHANNELS:
        return f"{x.shape[-1]} channels > {MAX_CHANNELS}"
    return None


dispatch.register("layer_norm", "triton", layer_norm, unsupported)
dispatch.register("add_layer_norm", "triton", add_layer_norm, unsupported)
