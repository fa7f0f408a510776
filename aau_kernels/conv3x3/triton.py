"""Triton backend of ``conv3x3``: implicit GEMM on channels-last rows, the epilogue fused.

Forward (``_conv3x3_fwd_kernel``): a program computes ``BLOCK_P`` consecutive pixels (flat over
N·H·W, so a tile may span image rows) × all output channels. For each of the nine taps it loads
the neighbours' channel rows (``[BLOCK_P, C]``, contiguous in channels-last memory, zero where
the neighbour falls outside its image) and accumulates their product with that tap's ``[C, O]``
weights in float32; the taps of one program read mostly the same lines, so the nine loads cost
about three reads of the input from L2 and one from memory. Lead channels (a second input read
where it lies, as if concatenated before x) are too narrow for a tap's dot: their nine taps
each become the columns of one ``[BLOCK_P, 9·L]`` tile (im2col), multiplied once before the
taps' dots. The weight is read as ``[3, 3, L + C, O]`` rows (each tap's lead rows, then its
``[C, O]`` block), in place where it comes laid out so (``conv3x3.tap_major``). Bias, then the
ReLU or the residual, then one store. Channels are padded to powers of two ≥ 16 in registers
only (masked loads).
Backward: the ReLU's or the residual's share is elementwise, the convolution's is ATen's
``convolution_backward`` (cuDNN) on the concatenated input, so gradients match the reference's
formula.
"""
from __future__ import annotations

from typing import Optional

import torch
import triton
import triton.language as tl

from .. import dispatch
from ..matmul_common import bias_relu_residual_store, dot_width
from ..triton_common import FusedOp, call_backward, interpreting, on_device_of
from .layout import tap_rows
from .reference import with_lead

INTERPRETING = interpreting()
# Pixels a program, its warps, and the software-pipelining stages of the tap loop (the next
# tap's loads in flight during the current dot), by layer sweeps on the H200 (2026-12-24,
# bench/NOTES.md): with whole channel rows (C a power of two ≥ 16) three stages of
# asynchronous copies win (16 → 64: 0.049 against 0.059 ms with one; 64 → 16: 0.087 against
# 0.096); with masked channel lanes one stage of plain L1-cached loads wins (24 → 64: 0.084
# against 0.093 ms with three; 8 → 16: 0.030 against 0.041). Four warps: eight were equal or
# slower for every layer. The channel counts are compile-time constants: as runtime values (24,
# 8: not multiples of 16) the input rows loaded one element at a time.
BLOCK_PIXELS = 128
NUM_WARPS = 4
STAGES = 3
MASKED_CHANNEL_STAGES = 1
MAX_CHANNELS = 256  # the nine [C, O] weight tiles a program streams; the model's widest is 64
MAX_LEAD_CHANNELS = 7  # the lead tile [BLOCK_P, 9·L] at most 64 wide


@triton.jit
def _conv3x3_fwd_kernel(X, LEAD, W, B, RESIDUAL, Y, P, H, Wd, C: tl.constexpr, O: tl.constexpr,
                        LEAD_C: tl.constexpr, HAS_BIAS: tl.constexpr, RELU: tl.constexpr,
                        HAS_RESIDUAL: tl.constexpr, PRECISION: tl.constexpr, UPCAST: tl.constexpr,
                        STAGES: tl.constexpr, BLOCK_P: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_O: tl.constexpr,
                        BLOCK_LEAD: tl.constexpr):
    pix = tl.program_id(0) * BLOCK_P + tl.arange(0, BLOCK_P)
    pix_ok = pix < P
    col = pix % Wd
    row = (pix // Wd) % H
    cin = tl.arange(0, BLOCK_C)
    cout = tl.arange(0, BLOCK_O)
    cin_ok, cout_ok = cin < C, cout < O
    acc = tl.zeros([BLOCK_P, BLOCK_O], tl.float32)
    if LEAD_C > 0:
        # Column j of the lead tile: lead channel j // 9 at tap j % 9, one 2-D gather. The
        # select keeps the dot's A operand in registers: as a plain load result Triton (3.6)
        # stages it in shared memory pixel-major (a transposed wgmma operand), and that kernel
        # faulted on the H200 (bench/NOTES.md, fifteenth session).
        j = tl.arange(0, BLOCK_LEAD)
        j_ok = j < 9 * LEAD_C
        j_dy = (j % 9) // 3 - 1
        j_dx = j % 3 - 1
        j_row = row[:, None] + j_dy[None, :]
        j_col = col[:, None] + j_dx[None, :]
        j_inside = (pix_ok[:, None] & j_ok[None, :]) & (j_row >= 0) & (j_row < H) & (j_col >= 0) & (j_col < Wd)
        j_src = (pix[:, None] + (j_dy * Wd + j_dx)[None, :]).to(tl.int64) * LEAD_C + (j // 9)[None, :]
        lead = tl.where(j_ok[None, :], tl.load(LEAD + j_src, mask=j_inside, other=0.0), 0.0)
        lead_w = tl.load(W + ((j % 9) * (LEAD_C + C) + j // 9)[:, None] * O + cout[None, :],
                         mask=j_ok[:, None] & cout_ok[None, :], other=0.0)
        if UPCAST:  # the interpreter's dot takes float32 tiles
            lead, lead_w = lead.to(tl.float32), lead_w.to(tl.float32)
        acc = tl.dot(lead, lead_w, acc, input_precision=PRECISION)
    for tap in tl.range(0, 9, num_stages=STAGES):
        dy = tap // 3 - 1
        dx = tap % 3 - 1
        # The neighbour (row + dy, col + dx) of the same image, or zero padding.
        inside = pix_ok & (row + dy >= 0) & (row + dy < H) & (col + dx >= 0) & (col + dx < Wd)
        src = (pix + dy * Wd + dx).to(tl.int64)
        x = tl.load(X + src[:, None] * C + cin[None, :], mask=inside[:, None] & cin_ok[None, :], other=0.0)
        w = tl.load(W + (tap * (LEAD_C + C) + LEAD_C + cin[:, None]) * O + cout[None, :],
                    mask=cin_ok[:, None] & cout_ok[None, :], other=0.0)
        if UPCAST:
            x, w = x.to(tl.float32), w.to(tl.float32)
        acc = tl.dot(x, w, acc, input_precision=PRECISION)
    bias_relu_residual_store(acc, Y, B, RESIDUAL, pix.to(tl.int64), cout, P, O, HAS_BIAS, RELU, HAS_RESIDUAL)


def _empty(shape, dtype, device) -> torch.Tensor:
    """The output buffer (tests replace this to poison it with NaN)."""
    return torch.empty(shape, dtype=dtype, device=device, memory_format=torch.channels_last)


def stages(channels: int) -> int:
    """The tap loop's pipelining stages for ``channels`` input channels (see STAGES)."""
    return STAGES if dot_width(channels) == channels else MASKED_CHANNEL_STAGES


def _forward(x, weight, bias, residual, lead, relu: bool):
    n, c, h, w = x.shape
    o = weight.shape[0]
    lead_c = 0 if lead is None else lead.shape[1]
    x = x.contiguous(memory_format=torch.channels_last)
    taps = tap_rows(weight, x.dtype)
    if lead is not None:
        lead = lead.contiguous(memory_format=torch.channels_last)
    if bias is not None:
        bias = bias.to(x.dtype).contiguous()
    if residual is not None:
        residual = residual.contiguous(memory_format=torch.channels_last)
    y = _empty((n, o, h, w), x.dtype, x.device)
    p = n * h * w
    # float32 follows cuDNN's TF32 setting; for half inputs "tf32" is ignored (as in the row kernels).
    ieee = INTERPRETING or (x.dtype == torch.float32 and not torch.backends.cudnn.allow_tf32)
    with on_device_of(x):
        _conv3x3_fwd_kernel[(triton.cdiv(p, BLOCK_PIXELS),)](
            x, lead, taps, bias, residual, y, p, h, w, c, o, lead_c,
            HAS_BIAS=bias is not None, RELU=relu, HAS_RESIDUAL=residual is not None,
            PRECISION="ieee" if ieee else "tf32", UPCAST=INTERPRETING,
            STAGES=stages(c), BLOCK_P=BLOCK_PIXELS, BLOCK_C=dot_width(c), BLOCK_O=dot_width(o),
            BLOCK_LEAD=dot_width(9 * lead_c), num_warps=NUM_WARPS)
    return y


@torch.library.custom_op("aau_kernels::conv3x3_triton", mutates_args=())
def conv3x3_op(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor], residual: Optional[torch.Tensor],
               lead: Optional[torch.Tensor], relu: bool) -> torch.Tensor:
    return _forward(x, weight, bias, residual, lead, relu)


@conv3x3_op.register_fake
def _(x, weight, bias, residual, lead, relu):
    n, _, h, w = x.shape
    return x.new_empty((n, weight.shape[0], h, w)).contiguous(memory_format=torch.channels_last)


def _conv_backward(grad: torch.Tensor, x: torch.Tensor, weight: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(dx, dweight, dbias) of the convolution in x's dtype, the weight's (and the bias's) in
    the weight's dtype."""
    dx, dweight, dbias = torch.ops.aten.convolution_backward(
        grad, x, weight.to(x.dtype), [weight.shape[0]], [1, 1], [1, 1], [1, 1], False, [0, 0], 1, [True, True, True])
    return dx, dweight.to(weight.dtype), dbias.to(weight.dtype)


conv3x3_bwd_op = torch.library.custom_op("aau_kernels::conv3x3_triton_bwd", mutates_args=())(_conv_backward)


@conv3x3_bwd_op.register_fake
def _(grad, x, weight):
    return torch.empty_like(x), torch.empty_like(weight), weight.new_empty((weight.shape[0],))


def _setup_context(ctx, inputs, output):
    x, weight, bias, residual, lead, relu = inputs
    ctx.save_for_backward(x, weight, lead, output if relu else None)
    ctx.bias_dtype = None if bias is None else bias.dtype
    ctx.has_residual = residual is not None


def _autograd_backward(ctx, grad):
    x, weight, lead, rectified = ctx.saved_tensors
    if rectified is not None:
        grad = grad.masked_fill(rectified <= 0, 0)
    dinputs, dweight, dbias = call_backward(conv3x3_bwd_op, _conv_backward, grad, with_lead(x, lead), weight)
    dbias = None if ctx.bias_dtype is None else dbias.to(ctx.bias_dtype)
    dlead = None if lead is None else dinputs[:, : lead.shape[1]]
    dx = dinputs if lead is None else dinputs[:, lead.shape[1]:]
    return dx, dweight, dbias, grad if ctx.has_residual else None, dlead, None


_conv3x3 = FusedOp("Conv3x3Triton", conv3x3_op, _forward, _setup_context, _autograd_backward)


def conv3x3(x, weight, bias, residual, lead, *, relu: bool) -> torch.Tensor:
    return _conv3x3(x, weight, bias, residual, lead, relu)


def unsupported(x, weight, bias, residual, lead, *, relu: bool) -> Optional[str]:
    if x.device.type != "cuda" and not INTERPRETING:
        return f"{x.device.type} tensors need TRITON_INTERPRET=1"
    if x.dtype == torch.float64:
        return "float64 (float32, float16, bfloat16 only)"
    if max(x.shape[1], weight.shape[0]) > MAX_CHANNELS:
        return f"{max(x.shape[1], weight.shape[0])} channels > {MAX_CHANNELS}"
    if lead is not None and lead.shape[1] > MAX_LEAD_CHANNELS:
        return f"{lead.shape[1]} lead channels > {MAX_LEAD_CHANNELS}"
    if x.numel() >= 2 ** 31 or x.shape[0] * weight.shape[0] * x.shape[2] * x.shape[3] >= 2 ** 31:
        return "tensors of 2**31 elements or more"
    return None


dispatch.register("conv3x3", "triton", conv3x3, unsupported)
