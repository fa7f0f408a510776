"""Triton window attention (SPEC §1.1): fused forward and backward.

Both kernels read q, k, v (and dO) in image layout ``[B, H, W, heads, d]`` through their
strides, so q, k, v may be views of one packed qkv projection. Padding, the cyclic shift,
the window partition, the region mask and the relative-position bias are index arithmetic
inside the kernels: no padded, rolled, partitioned, bias or mask tensor is built.

Programs: each program serves one head and loops over a run of consecutive windows, stepping
from one to the next with carries (no integer division in the loop), a launch of about 16
(forward) / 8 (backward) programs per SM.
Program ids put the head fastest, so the heads of a window, which share the 128-byte lines of
the packed layout, run side by side. The bias tile of the head is gathered from the table once
per program and stays in registers: as 4096 scattered loads it is more L1 traffic than a
window's q, k, v and out together. The M² tokens are padded to a power-of-two tile (64 for
M = 7, 8) in registers only. Logits are kept in the log2 domain (scale · log2 e applied to QKᵀ
in float32, the gathered table multiplied by log2 e) so the softmax is one ``exp2`` per logit;
statistics are float32, the whole row of a window is one tile (no online softmax needed).

Backward: each window recomputes S and P from q, k (nothing but the inputs is saved), then
dV = Pᵀ dO, dP = dO Vᵀ, dS = P ∘ (dP − rowsum(P ∘ dP)) (rowsum(P ∘ dP) = rowsum(dO ∘ O), so O
is not read), dQ = scale · dS K, dK = scale · dSᵀ Q. Every token belongs to exactly one window,
so dq, dk, dv are plain stores. The table gradient is deterministic and atomic-free: each program
sums its dS tiles (indexed by the in-window pair (a, b), the same for every window) in a float32
register tile and writes it once; ``torch.sum`` over programs and a small kernel that maps the
M²×M² pairs onto the (2M−1)² table rows finish it in a fixed order.

Masking: a key is excluded when it lies outside H×W or (shifted) carries another region label;
padded queries (outside H×W, cropped) get no key at all and output nothing, which is harmless
because their outputs are never stored and their dO rows are zero. Windows that lie inside the
image after the shift (most of them: all their tokens are valid with one label, known from the
window position alone) skip the per-logit mask.

On CPU the kernels run under ``TRITON_INTERPRET=1`` (how the tests run without a GPU); there
half-precision tiles are cast to float32 before ``tl.dot`` (the interpreter's bf16 dot is broken).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import triton
import triton.language as tl

from .. import dispatch
from ..triton_common import FusedOp, call_backward, interpreting, on_device_of

LOG2E = 1.4426950408889634
LOG2E_CONSTEXPR = tl.constexpr(LOG2E)
# Triton decides at decoration time (this import) whether kernels run in the interpreter.
INTERPRET = interpreting()
MAX_WINDOW = 8  # M² ≤ 64 tokens: one register tile
MAX_HEAD_DIM = 64
REGIONS = tl.constexpr(16)  # one-hot width for Swin's 9 region labels (tl.dot needs K ≥ 16)


@dataclass(frozen=True)
class Launch:
    """Launch parameters of one kernel: programs per SM (each loops over windows of one head),
    warps per program, software-pipelining stages and a register cap per thread (None: the
    compiler's choice; fewer registers let more programs share an SM). bench/tune.py sweeps
    them."""

    programs_per_sm: int
    num_warps: int
    num_stages: int
    maxnreg: Optional[int] = None


# 16-bit tiles: chosen by a sweep timed in CUDA graphs (GPU time alone) on an H200, 2026-12-23,
# s2 L0 bf16, d = 16, M = 7 (bench/NOTES.md): 4 warps, 2 stages, 128 registers a thread —
# forward 0.134 → 0.065 ms, backward 0.385 → 0.169 ms against the earlier 8-warp choices, which
# a host-bound sweep had picked; then a third forward stage (bench/tune.py on an H100, the same
# day: 0.0695 → 0.0619 ms with L2 flushed). Under the cap the backward spills ≈ 276 B a thread
# and the forward 44 B (ptxas for sm_90, Triton 3.9); both are still the fastest (timed at
# d = 16 only: at d = 64 the 3-stage forward spills 172 B and takes 80 KB of shared memory). The
# backward's programs each write a BLOCK² float32 partial table gradient, so few programs keep
# those ≈ 17 MB.
FORWARD = Launch(programs_per_sm=16, num_warps=4, num_stages=3, maxnreg=128)
BACKWARD = Launch(programs_per_sm=8, num_warps=4, num_stages=2, maxnreg=128)
# float32 tiles keep the earlier uncapped 8-warp launches: at 4 warps the float32 backward
# spills ≈ 270 B a thread where 8 warps spill none, and neither width was timed in float32.
FLOAT32_FORWARD = Launch(programs_per_sm=16, num_warps=8, num_stages=1)
FLOAT32_BACKWARD = Launch(programs_per_sm=8, num_warps=8, num_stages=2)
# The interpreter runs programs one after another, so two groups per head cost nothing and
# still exercise the loop over windows and the cross-program reduction.
INTERPRETER_GROUPS = 2


@triton.jit
def _first_window(group, n_win_h, n_win_w, WINDOWS_PER_PROGRAM: tl.constexpr):
    """(window id, batch, window row, window column) of a program's first window: a program
    serves windows group · WINDOWS_PER_PROGRAM onwards, one after another."""
    window_id = group * WINDOWS_PER_PROGRAM
    wins_per_image = n_win_h * n_win_w
    rest = window_id % wins_per_image
    return window_id, window_id // wins_per_image, rest // n_win_w, rest % n_win_w


@triton.jit
def _next_window(window_id, batch, win_y, win_x, n_win_h, n_win_w):
    """The window after (batch, win_y, win_x) in raster order: carries instead of divisions."""
    win_x += 1
    row_end = win_x == n_win_w
    win_x = tl.where(row_end, 0, win_x)
    win_y += row_end.to(tl.int32)
    image_end = win_y == n_win_h
    win_y = tl.where(image_end, 0, win_y)
    return window_id + 1, batch + image_end.to(tl.int32), win_y, win_x


@triton.jit
def _window_tokens(window_id, batch, win_y, win_x, n_windows, n_win_h, n_win_w, H, W, shift,
                   WINDOW: tl.constexpr, BLOCK: tl.constexpr):
    """Image coordinates of the BLOCK tile slots of one window of the rolled, padded grid.

    Returns (row, column, valid, region label, interior): slot t < M² is token
    (t // M, t % M) of the window; slots ≥ M², tokens outside H×W and windows ≥ n_windows
    are not valid. Rolling by −shift is the index map rolled[r] = padded[(r + shift) mod Hp].
    ``interior`` (a scalar) says that every token is valid with one label, so the window
    needs no per-logit mask: the window lies inside H×W after the shift, which also keeps it
    off the last window row and column, the only ones that hold other regions.
    """
    hp = n_win_h * WINDOW
    wp = n_win_w * WINDOW

    t = tl.arange(0, BLOCK)
    in_window = t < WINDOW * WINDOW
    ry = win_y * WINDOW + t // WINDOW  # position in the rolled padded grid
    rx = win_x * WINDOW + t % WINDOW
    oy = ry + shift
    oy = tl.where(oy >= hp, oy - hp, oy)  # position in the unrolled padded grid
    ox = rx + shift
    ox = tl.where(ox >= wp, ox - wp, ox)
    # Windows past the end (a program's last round) have no valid token. (A scalar mask
    # folded into the row limit: `vector & scalar` of booleans is broken in the 3.9 interpreter.)
    live = window_id < n_windows
    valid = in_window & (oy < tl.where(live, H, 0)) & (ox < W)
    # Swin's regions: [0, n−M), [n−M, n−σ), [n−σ, n) per axis, labelled on the rolled grid.
    part_y = (ry >= hp - WINDOW).to(tl.int32) + (ry >= hp - shift).to(tl.int32)
    part_x = (rx >= wp - WINDOW).to(tl.int32) + (rx >= wp - shift).to(tl.int32)
    label = tl.where(shift > 0, part_y * 3 + part_x, 0)
    overhang = tl.maximum((win_y + 1) * WINDOW + shift - H, (win_x + 1) * WINDOW + shift - W)
    interior = tl.where(live, overhang, 1) <= 0
    return oy, ox, valid, label, interior


@triton.jit
def _row_offsets(batch, oy, ox, head, s_b, s_h, s_w, s_n):
    """Element offsets of the (token, head) rows of a [B, H, W, heads, d] tensor."""
    return batch.to(tl.int64) * s_b + oy.to(tl.int64) * s_h + ox.to(tl.int64) * s_w + head.to(tl.int64) * s_n


@triton.jit
def _load_rows(ptr, rows, s_d, valid, HEAD_DIM: tl.constexpr, HEAD_BLOCK: tl.constexpr, INTERPRET: tl.constexpr):
    """[BLOCK, HEAD_BLOCK] tile of rows (zeros where not valid), in the dtype tl.dot takes."""
    dim = tl.arange(0, HEAD_BLOCK)
    mask = valid[:, None] & (dim[None, :] < HEAD_DIM)
    tile = tl.load(ptr + rows[:, None] + dim[None, :] * s_d, mask=mask, other=0.0)
    if INTERPRET:
        tile = tile.to(tl.float32)
    return tile


@triton.jit
def _store_rows(ptr, rows, s_d, valid, tile, HEAD_DIM: tl.constexpr, HEAD_BLOCK: tl.constexpr):
    dim = tl.arange(0, HEAD_BLOCK)
    mask = valid[:, None] & (dim[None, :] < HEAD_DIM)
    tl.store(ptr + rows[:, None] + dim[None, :] * s_d, tile.to(ptr.dtype.element_ty), mask=mask)


@triton.jit
def _bias_log2(table, head, s_tr, s_tn, WINDOW: tl.constexpr, BLOCK: tl.constexpr):
    """[BLOCK, BLOCK] float32 log2(e) · table[(ya−yb+M−1)(2M−1) + (xa−xb+M−1), head].

    The row index splits into r(a) − c(b), so the gather index is one subtraction per logit.
    Key slots ≥ M² get −inf (they never take part); query slots ≥ M² repeat the last token's
    row so that every row stays finite.
    """
    span: tl.constexpr = 2 * WINDOW - 1
    t = tl.arange(0, BLOCK)
    a = tl.minimum(t, WINDOW * WINDOW - 1)
    r = (a // WINDOW + WINDOW - 1) * span + a % WINDOW + WINDOW - 1
    c = (t // WINDOW) * span + t % WINDOW
    key_in_window = t < WINDOW * WINDOW
    offsets = (r[:, None] - c[None, :]) * s_tr + head * s_tn
    bias = tl.load(table + offsets, mask=key_in_window[None, :], other=float("-inf"))
    return bias.to(tl.float32) * LOG2E_CONSTEXPR


@triton.jit
def _probabilities(q, k, bias_log2, valid, label, interior, qk_scale, PRECISION: tl.constexpr):
    """Unnormalised softmax numerators P̃ [BLOCK, BLOCK] (float32) and 1 / rowsum(P̃).

    Rows without any allowed key (padded queries) are all zero.
    """
    s = tl.dot(q, tl.trans(k), input_precision=PRECISION) * qk_scale + bias_log2
    # Slots ≥ M² are already excluded by the bias (−inf). The per-logit mask is needed only
    # where a window token lies outside H×W or the window spans two regions.
    if not interior:
        code = tl.where(valid, label, -1)  # region label of valid tokens, −1 for the others
        # allowed[a, b] = onehot(a) · onehot(b): 1 iff both are valid with one label. As a
        # 0/1 product it is built from per-token vectors in the load layout, which keeps the
        # index math of the logit layout out of the registers.
        onehot = (code[:, None] == tl.arange(0, REGIONS)[None, :]).to(q.dtype)
        allowed = tl.dot(onehot, tl.trans(onehot), input_precision=PRECISION)
        s = tl.where(allowed > 0.5, s, float("-inf"))
    row_max = tl.max(s, 1)
    row_max = tl.where(row_max == float("-inf"), 0.0, row_max)
    p = tl.exp2(s - row_max[:, None])
    row_sum = tl.sum(p, 1)
    inv_sum = 1.0 / tl.where(row_sum > 0, row_sum, 1.0)  # empty rows: P̃ = 0 already
    return p, inv_sum


# Sizes vary per call; specialising on them (divisibility by 16) would only multiply variants.
SIZE_ARGS = ("H", "W", "heads", "n_windows", "n_win_h", "n_win_w", "shift")


@triton.jit(do_not_specialize=SIZE_ARGS)
def _window_attention_fwd_kernel(
    Q, K, V, TABLE, OUT,
    sq_b, sq_h, sq_w, sq_n, sq_d,
    sk_b, sk_h, sk_w, sk_n, sk_d,
    sv_b, sv_h, sv_w, sv_n, sv_d,
    so_b, so_h, so_w, so_n, so_d,
    st_r, st_n,
    H, W, heads, n_windows, n_win_h, n_win_w, shift, qk_scale,
    WINDOW: tl.constexpr, BLOCK: tl.constexpr, HEAD_DIM: tl.constexpr, HEAD_BLOCK: tl.constexpr,
    INTERPRET: tl.constexpr, PRECISION: tl.constexpr, WINDOWS_PER_PROGRAM: tl.constexpr,
):
    """One head, windows group · WINDOWS_PER_PROGRAM + i (i < WINDOWS_PER_PROGRAM):
    O = softmax(scale · Q Kᵀ + bias, masked) V for each window's tokens.

    Windows ≥ n_windows (the last round) are masked out. The trip count is a constexpr: the
    interpreter of Triton 3.6 cannot loop to a runtime bound.
    """
    pid = tl.program_id(0)
    head = pid % heads
    group = pid // heads
    bias_log2 = _bias_log2(TABLE, head, st_r, st_n, WINDOW, BLOCK)

    window_id, batch, win_y, win_x = _first_window(group, n_win_h, n_win_w, WINDOWS_PER_PROGRAM)
    for i in range(WINDOWS_PER_PROGRAM):
        oy, ox, valid, label, interior = _window_tokens(window_id, batch, win_y, win_x, n_windows, n_win_h, n_win_w,
                                                        H, W, shift, WINDOW, BLOCK)
        q = _load_rows(Q, _row_offsets(batch, oy, ox, head, sq_b, sq_h, sq_w, sq_n), sq_d, valid, HEAD_DIM, HEAD_BLOCK, INTERPRET)
        k = _load_rows(K, _row_offsets(batch, oy, ox, head, sk_b, sk_h, sk_w, sk_n), sk_d, valid, HEAD_DIM, HEAD_BLOCK, INTERPRET)
        v = _load_rows(V, _row_offsets(batch, oy, ox, head, sv_b, sv_h, sv_w, sv_n), sv_d, valid, HEAD_DIM, HEAD_BLOCK, INTERPRET)

        p, inv_sum = _probabilities(q, k, bias_log2, valid, label, interior, qk_scale, PRECISION)
        out = tl.dot(p.to(v.dtype), v, input_precision=PRECISION) * inv_sum[:, None]
        _store_rows(OUT, _row_offsets(batch, oy, ox, head, so_b, so_h, so_w, so_n), so_d, valid, out, HEAD_DIM, HEAD_BLOCK)
        window_id, batch, win_y, win_x = _next_window(window_id, batch, win_y, win_x, n_win_h, n_win_w)


@triton.jit(do_not_specialize=SIZE_ARGS)
def _window_attention_bwd_kernel(
    Q, K, V, TABLE, DO, DQ, DK, DV, DTILE,
    sq_b, sq_h, sq_w, sq_n, sq_d,
    sk_b, sk_h, sk_w, sk_n, sk_d,
    sv_b, sv_h, sv_w, sv_n, sv_d,
    sdo_b, sdo_h, sdo_w, sdo_n, sdo_d,
    sg_b, sg_h, sg_w, sg_n, sg_d,
    st_r, st_n,
    H, W, heads, n_windows, n_win_h, n_win_w, shift, qk_scale, scale,
    WINDOW: tl.constexpr, BLOCK: tl.constexpr, HEAD_DIM: tl.constexpr, HEAD_BLOCK: tl.constexpr,
    INTERPRET: tl.constexpr, PRECISION: tl.constexpr, WINDOWS_PER_PROGRAM: tl.constexpr,
):
    """One head, windows group · WINDOWS_PER_PROGRAM + i (i < WINDOWS_PER_PROGRAM): dq, dk, dv, and the
    sum of the windows' dS tiles. dq, dk, dv share the strides sg_* (fresh, same layout)."""
    pid = tl.program_id(0)
    head = pid % heads
    group = pid // heads
    bias_log2 = _bias_log2(TABLE, head, st_r, st_n, WINDOW, BLOCK)
    ds_sum = tl.zeros([BLOCK, BLOCK], dtype=tl.float32)

    window_id, batch, win_y, win_x = _first_window(group, n_win_h, n_win_w, WINDOWS_PER_PROGRAM)
    for i in range(WINDOWS_PER_PROGRAM):
        oy, ox, valid, label, interior = _window_tokens(window_id, batch, win_y, win_x, n_windows, n_win_h, n_win_w,
                                                        H, W, shift, WINDOW, BLOCK)
        q = _load_rows(Q, _row_offsets(batch, oy, ox, head, sq_b, sq_h, sq_w, sq_n), sq_d, valid, HEAD_DIM, HEAD_BLOCK, INTERPRET)
        k = _load_rows(K, _row_offsets(batch, oy, ox, head, sk_b, sk_h, sk_w, sk_n), sk_d, valid, HEAD_DIM, HEAD_BLOCK, INTERPRET)
        v = _load_rows(V, _row_offsets(batch, oy, ox, head, sv_b, sv_h, sv_w, sv_n), sv_d, valid, HEAD_DIM, HEAD_BLOCK, INTERPRET)
        do = _load_rows(DO, _row_offsets(batch, oy, ox, head, sdo_b, sdo_h, sdo_w, sdo_n), sdo_d, valid, HEAD_DIM, HEAD_BLOCK, INTERPRET)

        p, inv_sum = _probabilities(q, k, bias_log2, valid, label, interior, qk_scale, PRECISION)
        p = p * inv_sum[:, None]
        dv = tl.dot(tl.trans(p.to(do.dtype)), do, input_precision=PRECISION)
        dp = tl.dot(do, tl.trans(v), input_precision=PRECISION)
        ds = p * (dp - tl.sum(p * dp, 1)[:, None])  # gradient of the logits (natural units)
        ds_sum += ds
        dq = tl.dot(ds.to(k.dtype), k, input_precision=PRECISION) * scale
        dk = tl.dot(tl.trans(ds.to(q.dtype)), q, input_precision=PRECISION) * scale

        rows = _row_offsets(batch, oy, ox, head, sg_b, sg_h, sg_w, sg_n)
        _store_rows(DQ, rows, sg_d, valid, dq, HEAD_DIM, HEAD_BLOCK)
        _store_rows(DK, rows, sg_d, valid, dk, HEAD_DIM, HEAD_BLOCK)
        _store_rows(DV, rows, sg_d, valid, dv, HEAD_DIM, HEAD_BLOCK)
        window_id, batch, win_y, win_x = _next_window(window_id, batch, win_y, win_x, n_win_h, n_win_w)

    t = tl.arange(0, BLOCK)
    tl.store(DTILE + pid.to(tl.int64) * BLOCK * BLOCK + t[:, None] * BLOCK + t[None, :], ds_sum)


@triton.jit
def _table_grad_kernel(
    DS, DTABLE, st_r, st_n,
    WINDOW: tl.constexpr, BLOCK: tl.constexpr, TABLE_BLOCK: tl.constexpr,
):
    """dtable[r, head] = Σ dS[a, b] over the in-window pairs (a, b) at relative offset r.

    DS is the [heads, BLOCK, BLOCK] sum of dS over all windows. Row r stands for the offset
    (dy, dx) = (r // (2M−1) − (M−1), r % (2M−1) − (M−1)); for key b = (yb, xb) the matching
    query is a = (yb + dy, xb + dx) when that lies inside the window.
    """
    head = tl.program_id(0)
    span: tl.constexpr = 2 * WINDOW - 1
    r = tl.arange(0, TABLE_BLOCK)
    b = tl.arange(0, BLOCK)
    ya = (b // WINDOW)[None, :] + (r // span - (WINDOW - 1))[:, None]
    xa = (b % WINDOW)[None, :] + (r % span - (WINDOW - 1))[:, None]
    pair = (
        (r < span * span)[:, None] & (b < WINDOW * WINDOW)[None, :]
        & (ya >= 0) & (ya < WINDOW) & (xa >= 0) & (xa < WINDOW)
    )
    a = ya * WINDOW + xa
    ds = tl.load(DS + head * BLOCK * BLOCK + a * BLOCK + b[None, :], mask=pair, other=0.0)
    tl.store(DTABLE + r * st_r + head * st_n, tl.sum(ds, 1).to(DTABLE.dtype.element_ty), mask=r < span * span)


def _empty(shape, dtype, device) -> torch.Tensor:
    """Every buffer the kernels write (tests replace this to poison them with NaN)."""
    return torch.empty(shape, dtype=dtype, device=device)


class _Geometry:
    """Launch geometry of one call: windows, tile sizes and the effective shift."""

    def __init__(self, q: torch.Tensor, window: int, shift: int):
        b, h, w, self.heads, self.head_dim = q.shape
        self.h, self.w = h, w
        self.n_win_h, self.n_win_w = -(-h // window), -(-w // window)
        self.n_windows = b * self.n_win_h * self.n_win_w
        # SPEC §1.1 step 2: no roll when the padded grid is a single window.
        self.shift = shift if self.n_win_h > 1 or self.n_win_w > 1 else 0
        self.block = max(16, triton.next_power_of_2(window * window))
        self.head_block = max(16, triton.next_power_of_2(self.head_dim))
        self.precision = "ieee" if q.dtype == torch.float32 else "tf32"  # tf32 is unused for 16-bit inputs

    def constexprs(self, window: int) -> dict:
        return dict(WINDOW=window, BLOCK=self.block, HEAD_DIM=self.head_dim, HEAD_BLOCK=self.head_block,
                    INTERPRET=INTERPRET, PRECISION=self.precision)


def _plan(g: _Geometry, device: torch.device, programs_per_sm: int) -> tuple[int, int]:
    """(windows per program, window groups per head) for about programs_per_sm programs per
    SM; the trip count is rounded to a power of two so that few kernel variants get compiled."""
    if INTERPRET:
        groups = INTERPRETER_GROUPS
    else:
        sms = torch.cuda.get_device_properties(device).multi_processor_count
        groups = max(1, programs_per_sm * sms // g.heads)
    per_program = triton.next_power_of_2(-(-g.n_windows // groups))
    return per_program, -(-g.n_windows // per_program)


def _forward(q, k, v, table, window: int, shift: int, scale: float) -> torch.Tensor:
    g = _Geometry(q, window, shift)
    out = _empty(q.shape, q.dtype, q.device)
    launch = FORWARD if q.element_size() == 2 else FLOAT32_FORWARD
    per_program, groups = _plan(g, q.device, launch.programs_per_sm)
    with on_device_of(q):
        _window_attention_fwd_kernel[(groups * g.heads,)](
            q, k, v, table, out,
            *q.stride(), *k.stride(), *v.stride(), *out.stride(), *table.stride(),
            g.h, g.w, g.heads, g.n_windows, g.n_win_h, g.n_win_w, g.shift, scale * LOG2E,
            **g.constexprs(window), WINDOWS_PER_PROGRAM=per_program,
            num_warps=launch.num_warps, num_stages=launch.num_stages, maxnreg=launch.maxnreg,
        )
    return out


def _backward(grad_out, q, k, v, table, window: int, shift: int, scale: float):
    grad_out = grad_out.to(q.dtype)  # tl.dot needs dO in the dtype of P and V
    g = _Geometry(q, window, shift)
    dq, dk, dv = (_empty(q.shape, q.dtype, q.device) for _ in range(3))
    launch = BACKWARD if q.element_size() == 2 else FLOAT32_BACKWARD
    per_program, groups = _plan(g, q.device, launch.programs_per_sm)
    tiles = _empty((groups, g.heads, g.block, g.block), torch.float32, q.device)
    _window_attention_bwd_kernel[(groups * g.heads,)](
        q, k, v, table, grad_out, dq, dk, dv, tiles,
        *q.stride(), *k.stride(), *v.stride(), *grad_out.stride(), *dq.stride(), *table.stride(),
        g.h, g.w, g.heads, g.n_windows, g.n_win_h, g.n_win_w, g.shift, scale * LOG2E, scale,
        **g.constexprs(window), WINDOWS_PER_PROGRAM=per_program,
        num_warps=launch.num_warps if g.block == 64 else 4,  # windows of M ≤ 5: tiles of 16 or 32 slots
        num_stages=launch.num_stages, maxnreg=launch.maxnreg,
    )
    dtable = _empty(table.shape, table.dtype, table.device)
    span = 2 * window - 1
    _table_grad_kernel[(g.heads,)](
        tiles.sum(0), dtable, *dtable.stride(),
        WINDOW=window, BLOCK=g.block, TABLE_BLOCK=triton.next_power_of_2(span * span), num_warps=4,
    )
    return dq, dk, dv, dtable


@torch.library.custom_op("aau_kernels::window_attention_triton", mutates_args=())
def window_attention_op(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, table: torch.Tensor, window: int, shift: int, scale: float
) -> torch.Tensor:
    return _forward(q, k, v, table, window, shift, scale)


@window_attention_op.register_fake
def _(q, k, v, table, window, shift, scale):
    return q.new_empty(q.shape)


def _backward_on_device(
    grad_out: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, table: torch.Tensor,
    window: int, shift: int, scale: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    with on_device_of(q):
        return _backward(grad_out, q, k, v, table, window, shift, scale)


window_attention_bwd_op = torch.library.custom_op(
    "aau_kernels::window_attention_triton_bwd", mutates_args=())(_backward_on_device)


@window_attention_bwd_op.register_fake
def _(grad_out, q, k, v, table, window, shift, scale):
    return q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape), table.new_empty(table.shape)


def _setup_context(ctx, inputs, output):
    q, k, v, table, window, shift, scale = inputs
    ctx.save_for_backward(q, k, v, table)
    ctx.window, ctx.shift, ctx.scale = window, shift, scale


def _autograd_backward(ctx, grad_out):
    q, k, v, table = ctx.saved_tensors
    dq, dk, dv, dtable = call_backward(window_attention_bwd_op, _backward_on_device,
                                       grad_out, q, k, v, table, ctx.window, ctx.shift, ctx.scale)
    return dq, dk, dv, dtable, None, None, None


_window_attention = FusedOp("WindowAttentionTriton", window_attention_op, _forward, _setup_context, _autograd_backward)


def window_attention(q, k, v, table, *, window: int, shift: int, scale: float) -> torch.Tensor:
    return _window_attention(q, k, v, table, window, shift, scale)


def unsupported(q, k, v, table, *, window: int, shift: int, scale: float) -> Optional[str]:
    if q.device.type != "cuda" and not INTERPRET:
        return f"{q.device.type} tensors need TRITON_INTERPRET=1"
    if q.dtype not in (torch.float32, torch.float16, torch.bfloat16):
        return f"dtype {q.dtype} (float32, float16, bfloat16 only)"
    if window > MAX_WINDOW:
        return f"window {window} > {MAX_WINDOW}"
    if q.shape[-1] > MAX_HEAD_DIM:
        return f"head dim {q.shape[-1]} > {MAX_HEAD_DIM}"
    return None


dispatch.register("window_attention", "triton", window_attention, unsupported)
