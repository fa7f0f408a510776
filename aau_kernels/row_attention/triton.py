"""Triton backend of ``row_attention`` and ``row_logits`` (SPEC §1.2).

Notation: a program works on square tiles of BLOCK = B queries (i = i0 + ii) and B keys
(j = j0 + jj). For one tile pair the data–position term q_i·pk[j−i] reads the 2B − 1 table rows
of the offsets j − i ∈ (j0 − i0) + [−(B−1), B−1]: a *band*, handled as two [B, d] halves. Two
tensor-core GEMMs give ``G = Q · pk_bandᵀ`` as two [B, B] halves, and the per-row shift
``c2p[ii, jj] = G[ii, jj − ii + B − 1]`` is one select (the halves contribute complementary
columns modulo B) and one ``tl.gather`` of [B, B] (see ``_skew_rows``); the position–data term
pq[i−j]·k_j likewise from ``Hᵀ = pq_band · Kᵀ`` with ``p2c[ii, jj] = Hᵀ[ii − jj + B − 1, jj]``.
No [W, W, d] or [R, heads, W, W] tensor exists.

Forward: flash attention (online softmax, float32 statistics, exp2 with scale·log2(e) folded
into one multiply) over the key tiles a query tile can see; tiles excluded by ``kv_len`` or
the lower/upper masks are skipped. The log-sum-exp (log2 units) is saved for the backward.

Backward: one kernel recomputes P from the saved log-sum-exp once per tile pair and gives
every gradient. A program owns a (row chunk, head) — or, when rows alone cannot fill the GPU,
one of its diagonal groups — and visits the tile pairs diagonal by diagonal (key tile − query
tile = δ fixed): all pairs of a diagonal read the same band rows, so the band partials of both
table gradients are summed in registers over the diagonal and the chunk's rows and written once
per (chunk, head, δ); dq, dk and dv are accumulated in float32 scratch that the program owns
(the pairs of one diagonal touch distinct tiles), and a last kernel sums a row's groups, scales
and casts. A torch sum over the row chunks and one kernel that overlap-adds each diagonal's
band halves turn the partials into ``dpk``/``dpq``: no atomics, two runs give identical bits.
The gradient of a band term needs dS re-indexed by offset (``tl.gather`` of dS with the band
index), then a GEMM with the band rows.

``row_logits`` uses one program per (row, query tile, key tile): the data term and both band
GEMMs accumulate over heads (one GEMM over heads·d each), then two gathers, −inf where
excluded. Its backward is the attention backward with dS = the incoming gradient.
"""
from __future__ import annotations

from typing import Optional

import torch
import triton
import triton.language as tl

from .. import dispatch
from ..triton_common import FusedOp, call_backward, direct_launch, interpreting, on_device_of

LOG2E = 1.4426950408889634
MASK_CODES = {None: 0, "lower": 1, "upper": 2}
HEAD_DIMS = (16, 32, 64)
DTYPES = (torch.float16, torch.bfloat16, torch.float32)


# ----------------------------------------------------------------------------------------------
# Tile-level building blocks
# ----------------------------------------------------------------------------------------------


@triton.jit
def _key_tiles(i0, wq, kv_len, MASK: tl.constexpr, BLOCK: tl.constexpr):
    """Key tiles [lo, hi) with at least one key a query of the tile at i0 may attend."""
    lo = 0
    hi = tl.cdiv(kv_len, BLOCK)
    if MASK == 1:  # lower: keys j <= i
        hi = tl.minimum(hi, (tl.minimum(i0 + BLOCK, wq) - 1) // BLOCK + 1)
    if MASK == 2:  # upper: keys j >= i
        lo = i0 // BLOCK
    return lo, hi


@triton.jit
def _keep(i, j, wq, kv_len, MASK: tl.constexpr):
    """[BLOCK, BLOCK] bool: query i (a column) exists and may attend key j (a row vector)."""
    keep = (j < kv_len) & (i < wq)
    if MASK == 1:
        keep = keep & (j <= i)
    if MASK == 2:
        keep = keep & (j >= i)
    return keep


@triton.jit
def _needs_mask(i0, j0, kv_len, MASK: tl.constexpr, BLOCK: tl.constexpr):
    """Whether the tile pair at (i0, j0) holds an excluded key (else its mask is all true).
    Padded queries (i >= wq) need none: they are never stored and have lse = +inf."""
    partial = j0 + BLOCK > kv_len
    if MASK == 1:
        partial = partial | (j0 + BLOCK - 1 > i0)
    if MASK == 2:
        partial = partial | (j0 < i0 + BLOCK - 1)
    return partial


@triton.jit
def _load_rows(ptr, rows, n_rows, stride_row, stride_d, D: tl.constexpr, DT: tl.constexpr):
    """[len(rows), D] tile of a [n_rows, D] strided matrix, zero outside."""
    d = tl.arange(0, D)
    ok = (rows >= 0) & (rows < n_rows)
    tile = tl.load(ptr + rows[:, None] * stride_row + d[None, :] * stride_d, mask=ok[:, None], other=0.0)
    return tile.to(DT)


@triton.jit
def _band(table_ptr, first, table_rows, stride_t, stride_d, BLOCK: tl.constexpr, D: tl.constexpr,
          DT: tl.constexpr):
    """The band of a tile pair as its two halves: table rows first + [0, B) and first + B + [0, B)
    (zero outside the table)."""
    rows = first + tl.arange(0, BLOCK)
    lo = _load_rows(table_ptr, rows, table_rows, stride_t, stride_d, D, DT)
    hi = _load_rows(table_ptr, rows + BLOCK, table_rows, stride_t, stride_d, D, DT)
    return lo, hi


# The skew of a [B, 2B] band into a [B, B] tile: out[ii, jj] = band[ii, jj − ii + B − 1]. Row ii
# reads band columns B−1−ii .. 2B−2−ii, i.e. columns c >= B−1−ii of the low half and c < B−1−ii
# of the high half: complementary modulo B. So one select merges the halves and one gather of
# [B, B] with index (jj − ii + B − 1) mod B does the skew (B/32 shuffles per element, where a
# gather from the [B, 2B] band would cost twice that plus duplicated lanes). The reverse (dS
# re-indexed by offset) splits one gathered [B, B] tensor into the two halves the same way.


@triton.jit
def _skew_rows(lo, hi, BLOCK: tl.constexpr):
    """out[ii, jj] = [lo | hi][ii, jj − ii + B − 1] (a band along axis 1, e.g. G = Q·pk_bandᵀ)."""
    ii = tl.arange(0, BLOCK)[:, None]
    c = tl.arange(0, BLOCK)[None, :]
    merged = tl.where(c >= (BLOCK - 1) - ii, lo, hi)
    return tl.gather(merged, (c - ii + (BLOCK - 1)) & (BLOCK - 1), axis=1)


@triton.jit
def _skew_cols(lo, hi, BLOCK: tl.constexpr):
    """out[ii, jj] = [lo ; hi][ii − jj + B − 1, jj] (a band along axis 0, e.g. Hᵀ = pq_band·Kᵀ)."""
    r = tl.arange(0, BLOCK)[:, None]
    jj = tl.arange(0, BLOCK)[None, :]
    merged = tl.where(r >= (BLOCK - 1) - jj, lo, hi)
    return tl.gather(merged, (r - jj + (BLOCK - 1)) & (BLOCK - 1), axis=0)


@triton.jit
def _unskew_rows(ds, BLOCK: tl.constexpr):
    """dS by the offset j − i as band halves: band[ii, t] = dS[ii, t + ii − (B−1)] (0 outside)."""
    ii = tl.arange(0, BLOCK)[:, None]
    c = tl.arange(0, BLOCK)[None, :]
    picked = tl.gather(ds, (c + ii + 1) & (BLOCK - 1), axis=1)
    in_lo = c >= (BLOCK - 1) - ii
    return tl.where(in_lo, picked, 0.0), tl.where(in_lo, 0.0, picked)


@triton.jit
def _unskew_cols(ds, BLOCK: tl.constexpr):
    """dS by the offset i − j as band halves: band[t, jj] = dS[t + jj − (B−1), jj] (0 outside)."""
    c = tl.arange(0, BLOCK)[:, None]
    jj = tl.arange(0, BLOCK)[None, :]
    picked = tl.gather(ds, (c + jj + 1) & (BLOCK - 1), axis=0)
    in_lo = c >= (BLOCK - 1) - jj
    return tl.where(in_lo, picked, 0.0), tl.where(in_lo, 0.0, picked)


@triton.jit
def _scores(q, k, pk_lo, pk_hi, pq_lo, pq_hi, BLOCK: tl.constexpr, PREC: tl.constexpr):
    """Unscaled logits q_i·k_j + q_i·pk[j−i] + pq[i−j]·k_j of one tile, float32 [B, B]: the
    position terms from band GEMMs G = Q·pk_bandᵀ and Hᵀ = pq_band·Kᵀ, skewed, as the
    accumulator of Q·Kᵀ."""
    # The position terms are skewed in q's dtype (16-bit tiles: half the shared-memory traffic of
    # the layout conversions around the gathers; the reference rounds its einsums there too).
    c2p = _skew_rows(tl.dot(q, tl.trans(pk_lo), input_precision=PREC).to(q.dtype),
                     tl.dot(q, tl.trans(pk_hi), input_precision=PREC).to(q.dtype), BLOCK)
    p2c = _skew_cols(tl.dot(pq_lo, tl.trans(k), input_precision=PREC).to(q.dtype),
                     tl.dot(pq_hi, tl.trans(k), input_precision=PREC).to(q.dtype), BLOCK)
    return tl.dot(q, tl.trans(k), c2p.to(tl.float32) + p2c.to(tl.float32), input_precision=PREC)


# ----------------------------------------------------------------------------------------------
# row_attention forward
# ----------------------------------------------------------------------------------------------


@triton.jit
def _attention_fwd_kernel(
    q_ptr, k_ptr, v_ptr, pq_ptr, pk_ptr, o_ptr, lse_ptr,
    sq_r, sq_h, sq_w, sq_d, sk_r, sk_h, sk_w, sk_d, sv_r, sv_h, sv_w, sv_d,
    spq_h, spq_t, spq_d, spk_h, spk_t, spk_d, so_r, so_h, so_w, so_d,
    heads, wq, wk, kv_len, table_rows, qk_scale,
    MASK: tl.constexpr, BLOCK: tl.constexpr, D: tl.constexpr, DT: tl.constexpr, PREC: tl.constexpr,
):
    # Program = (row, head, query tile), query tiles fastest so a row's K/V are shared in L2.
    n_qt = tl.cdiv(wq, BLOCK)
    pid = tl.program_id(0)
    m = pid % n_qt
    h = (pid // n_qt) % heads
    r = (pid // (n_qt * heads)).to(tl.int64)
    p = (table_rows + 1) // 2
    i0 = m * BLOCK
    i = i0 + tl.arange(0, BLOCK)

    q = _load_rows(q_ptr + r * sq_r + h * sq_h, i, wq, sq_w, sq_d, D, DT)
    k_row = k_ptr + r * sk_r + h * sk_h
    v_row = v_ptr + r * sv_r + h * sv_h
    pq_head = pq_ptr + h * spq_h
    pk_head = pk_ptr + h * spk_h

    m_i = tl.full([BLOCK], float("-inf"), tl.float32)
    l_i = tl.zeros([BLOCK], tl.float32)
    acc = tl.zeros([BLOCK, D], tl.float32)
    lo, hi = _key_tiles(i0, wq, kv_len, MASK, BLOCK)
    for n in range(lo, hi):
        j0 = n * BLOCK
        j = j0 + tl.arange(0, BLOCK)
        k = _load_rows(k_row, j, wk, sk_w, sk_d, D, DT)
        v = _load_rows(v_row, j, wk, sv_w, sv_d, D, DT)
        pk_lo, pk_hi = _band(pk_head, j0 - i0 - BLOCK + p, table_rows, spk_t, spk_d, BLOCK, D, DT)
        pq_lo, pq_hi = _band(pq_head, i0 - j0 - BLOCK + p, table_rows, spq_t, spq_d, BLOCK, D, DT)
        s = _scores(q, k, pk_lo, pk_hi, pq_lo, pq_hi, BLOCK, PREC)
        if _needs_mask(i0, j0, kv_len, MASK, BLOCK):
            s = tl.where(_keep(i[:, None], j[None, :], wq, kv_len, MASK), s, float("-inf"))
        # Statistics in log2 units of the scaled logits; scale·log2(e) applied in one FMA.
        m_new = tl.maximum(m_i, tl.max(s, 1) * qk_scale)
        m_ref = tl.where(m_new == float("-inf"), 0.0, m_new)  # rows with no key yet: avoid inf − inf
        probs = tl.math.exp2(s * qk_scale - m_ref[:, None])
        alpha = tl.math.exp2(m_i - m_ref)
        l_i = l_i * alpha + tl.sum(probs, 1)
        acc = tl.dot(probs.to(DT), v, acc * alpha[:, None], input_precision=PREC)
        m_i = m_new

    # A query with no key at all (mask "upper", i >= kv_len) outputs 0; its lse is +inf so
    # that the backward's P = exp2(s − lse) is 0 for it.
    has_key = l_i > 0.0
    l_safe = tl.where(has_key, l_i, 1.0)
    out = acc / l_safe[:, None]
    d = tl.arange(0, D)
    o_ptrs = o_ptr + r * so_r + h * so_h + i[:, None] * so_w + d[None, :] * so_d
    tl.store(o_ptrs, out.to(o_ptr.dtype.element_ty), mask=(i < wq)[:, None])
    lse = tl.where(has_key, m_i + tl.math.log2(l_safe), float("inf"))
    tl.store(lse_ptr + (r * heads + h) * wq + i, lse, mask=i < wq)


# ----------------------------------------------------------------------------------------------
# Backward (shared by row_attention and row_logits)
# ----------------------------------------------------------------------------------------------


@triton.jit
def _bwd_delta_kernel(
    o_ptr, do_ptr, delta_ptr, so_r, so_h, so_w, so_d, sdo_r, sdo_h, sdo_w, sdo_d,
    heads, wq, BLOCK: tl.constexpr, D: tl.constexpr,
):
    """delta_i = Σ_d dO_id · O_id (float32), the softmax-backward row term."""
    n_qt = tl.cdiv(wq, BLOCK)
    pid = tl.program_id(0)
    m = pid % n_qt
    rh = (pid // n_qt).to(tl.int64)
    r = rh // heads
    h = rh % heads
    i = m * BLOCK + tl.arange(0, BLOCK)
    o = _load_rows(o_ptr + r * so_r + h * so_h, i, wq, so_w, so_d, D, tl.float32)
    do = _load_rows(do_ptr + r * sdo_r + h * sdo_h, i, wq, sdo_w, sdo_d, D, tl.float32)
    tl.store(delta_ptr + rh * wq + i, tl.sum(o * do, 1), mask=i < wq)


@triton.jit
def _tile_ds(
    q, k, v_row, do_row, lse_row, delta_row, dl_row, pk_lo, pk_hi, pq_lo, pq_hi, i0, j0,
    sv_w, sv_d, sdo_w, sdo_d, sdl_i, sdl_j, wq, wk, kv_len, qk_scale,
    LOGITS: tl.constexpr, MASK: tl.constexpr, BLOCK: tl.constexpr, D: tl.constexpr, DT: tl.constexpr,
    PREC: tl.constexpr,
):
    """dS (gradient of the scaled logits, float32 [B, B]) of one tile pair, with P and dO.

    Attention: recompute P = exp2(s·scale·log2e − lse), dS = P ∘ (dO·Vᵀ − delta).
    Logits: dS is the incoming gradient itself (excluded pairs read as 0); P, dO are unused.
    """
    i = i0 + tl.arange(0, BLOCK)
    j = j0 + tl.arange(0, BLOCK)
    if LOGITS:
        keep = _keep(i[:, None], j[None, :], wq, kv_len, MASK)
        ds = tl.load(dl_row + i[:, None] * sdl_i + j[None, :] * sdl_j, mask=keep, other=0.0)
        probs = ds
        do = q
    else:
        do = _load_rows(do_row, i, wq, sdo_w, sdo_d, D, DT)
        v = _load_rows(v_row, j, wk, sv_w, sv_d, D, DT)
        lse = tl.load(lse_row + i, mask=i < wq, other=float("inf"))
        delta = tl.load(delta_row + i, mask=i < wq, other=0.0)
        s = _scores(q, k, pk_lo, pk_hi, pq_lo, pq_hi, BLOCK, PREC)
        probs = tl.math.exp2(s * qk_scale - lse[:, None])
        if _needs_mask(i0, j0, kv_len, MASK, BLOCK):
            probs = tl.where(_keep(i[:, None], j[None, :], wq, kv_len, MASK), probs, 0.0)
        dp = tl.dot(do, tl.trans(v), input_precision=PREC)
        ds = probs * (dp - delta[:, None])
    return ds, probs, do


@triton.jit
def _bwd_kernel(
    q_ptr, k_ptr, v_ptr, pq_ptr, pk_ptr, do_ptr, lse_ptr, delta_ptr, dl_ptr,
    dq_acc_ptr, dk_acc_ptr, dv_acc_ptr, dpq_part_ptr, dpk_part_ptr,
    sq_r, sq_h, sq_w, sq_d, sk_r, sk_h, sk_w, sk_d, sv_r, sv_h, sv_w, sv_d,
    spq_h, spq_t, spq_d, spk_h, spk_t, spk_d, sdo_r, sdo_h, sdo_w, sdo_d, sdl_r, sdl_i, sdl_j,
    rows, heads, wq, wk, kv_len, table_rows, qk_scale, rows_per_program, groups,
    LOGITS: tl.constexpr, MASK: tl.constexpr, BLOCK: tl.constexpr, D: tl.constexpr, DT: tl.constexpr,
    PREC: tl.constexpr,
):
    """Gradients of one (row chunk, head, diagonal group): the tile pairs of every
    ``groups``-th diagonal n − m = δ, visited diagonal by diagonal.

    Along a diagonal every pair reads the same band rows, so the band partials of both tables
    are summed in registers over the diagonal's pairs and the chunk's rows and written once per
    (chunk, head, δ). dq, dk, dv (unscaled) are accumulated in float32 scratch owned by the
    program: one slice per group, each pair of one diagonal touching its own tiles.
    """
    n_qt = tl.cdiv(wq, BLOCK)
    n_kt = tl.cdiv(wk, BLOCK)
    n_kv = tl.cdiv(kv_len, BLOCK)
    pid = tl.program_id(0)
    g = pid % groups
    h = (pid // groups) % heads
    chunk = pid // (groups * heads)
    r_lo = chunk * rows_per_program
    r_hi = tl.minimum(rows, r_lo + rows_per_program)
    p = (table_rows + 1) // 2
    t = tl.arange(0, BLOCK)
    d = tl.arange(0, D)
    tile = t[:, None] * D + d[None, :]
    pq_head = pq_ptr + h * spq_h
    pk_head = pk_ptr + h * spk_h
    n_diag = n_qt + n_kt - 1
    # float32 scratch [groups, rows, heads, W, D] (contiguous): this program owns its rows' part
    # of head h in slice g.
    head_part = (g * rows * heads + h).to(tl.int64) * wq * D
    key_part = (g * rows * heads + h).to(tl.int64) * wk * D

    for u in range(g, n_diag, groups):
        delta_t = u - (n_qt - 1)  # key tile − query tile
        m_lo = tl.maximum(0, -delta_t)
        m_hi = tl.minimum(n_qt, n_kv - delta_t)
        if MASK == 1:  # lower: key tiles up to the query tile
            m_hi = tl.where(delta_t <= 0, m_hi, m_lo)
        if MASK == 2:  # upper: key tiles from the query tile on
            m_hi = tl.where(delta_t >= 0, m_hi, m_lo)
        off = delta_t * BLOCK  # j0 − i0 on this diagonal
        pk_lo, pk_hi = _band(pk_head, off - BLOCK + p, table_rows, spk_t, spk_d, BLOCK, D, DT)
        pq_lo, pq_hi = _band(pq_head, -off - BLOCK + p, table_rows, spq_t, spq_d, BLOCK, D, DT)
        dpk_lo = tl.zeros([BLOCK, D], tl.float32)
        dpk_hi = tl.zeros([BLOCK, D], tl.float32)
        dpq_lo = tl.zeros([BLOCK, D], tl.float32)
        dpq_hi = tl.zeros([BLOCK, D], tl.float32)
        # Scratch tiles written on the previous diagonal by other threads are read below.
        tl.debug_barrier()
        for r in range(r_lo, r_hi):
            r64 = tl.cast(r, tl.int64)
            q_row = q_ptr + r64 * sq_r + h * sq_h
            k_row = k_ptr + r64 * sk_r + h * sk_h
            dq_row = dq_acc_ptr + r64 * heads * wq * D + head_part
            dk_row = dk_acc_ptr + r64 * heads * wk * D + key_part
            dv_row = dv_acc_ptr + r64 * heads * wk * D + key_part
            for m in range(m_lo, m_hi):
                i0 = m * BLOCK
                j0 = i0 + off
                i = i0 + t
                j = j0 + t
                q = _load_rows(q_row, i, wq, sq_w, sq_d, D, DT)
                k = _load_rows(k_row, j, wk, sk_w, sk_d, D, DT)
                ds, probs, do = _tile_ds(
                    q, k, v_ptr + r64 * sv_r + h * sv_h, do_ptr + r64 * sdo_r + h * sdo_h,
                    lse_ptr + (r64 * heads + h) * wq, delta_ptr + (r64 * heads + h) * wq, dl_ptr + r64 * sdl_r,
                    pk_lo, pk_hi, pq_lo, pq_hi, i0, j0, sv_w, sv_d, sdo_w, sdo_d, sdl_i, sdl_j, wq, wk, kv_len,
                    qk_scale, LOGITS, MASK, BLOCK, D, DT, PREC)
                j_ok = (j < wk)[:, None]
                if not LOGITS:  # first, so that P and dO are dead before dS is re-indexed
                    dv_ptrs = dv_row + j0 * D + tile
                    dv = tl.load(dv_ptrs, mask=j_ok, other=0.0)
                    dv = tl.dot(tl.trans(probs.to(DT)), do, dv, input_precision=PREC)
                    tl.store(dv_ptrs, dv, mask=j_ok)
                # The re-indexing gathers move dS in the dtype the dots take (the same values as
                # gathering float32 and casting after: a gather and a zero select are exact).
                ds_t = ds.to(DT)
                ds_k_lo, ds_k_hi = _unskew_rows(ds_t, BLOCK)  # by offset j − i: the pk band
                ds_q_lo, ds_q_hi = _unskew_cols(ds_t, BLOCK)  # by offset i − j: the pq band
                i_ok = (i < wq)[:, None]
                dq_ptrs = dq_row + i0 * D + tile
                dq = tl.load(dq_ptrs, mask=i_ok, other=0.0)
                dq = tl.dot(ds_t, k, dq, input_precision=PREC)
                dq = tl.dot(ds_k_lo, pk_lo, dq, input_precision=PREC)
                dq = tl.dot(ds_k_hi, pk_hi, dq, input_precision=PREC)
                tl.store(dq_ptrs, dq, mask=i_ok)
                dk_ptrs = dk_row + j0 * D + tile
                dk = tl.load(dk_ptrs, mask=j_ok, other=0.0)
                dk = tl.dot(tl.trans(ds_t), q, dk, input_precision=PREC)
                dk = tl.dot(tl.trans(ds_q_lo), pq_lo, dk, input_precision=PREC)
                dk = tl.dot(tl.trans(ds_q_hi), pq_hi, dk, input_precision=PREC)
                tl.store(dk_ptrs, dk, mask=j_ok)
                dpk_lo = tl.dot(tl.trans(ds_k_lo), q, dpk_lo, input_precision=PREC)
                dpk_hi = tl.dot(tl.trans(ds_k_hi), q, dpk_hi, input_precision=PREC)
                dpq_lo = tl.dot(ds_q_lo, k, dpq_lo, input_precision=PREC)
                dpq_hi = tl.dot(ds_q_hi, k, dpq_hi, input_precision=PREC)
        # Band partials of this (row chunk, head, diagonal): [2B, D] each; the pq band is
        # stored by its own offset i0 − j0, i.e. diagonal n_diag − 1 − u.
        base = (chunk * heads + h).to(tl.int64) * n_diag
        dpk_part = dpk_part_ptr + (base + u) * (2 * BLOCK * D)
        dpq_part = dpq_part_ptr + (base + n_diag - 1 - u) * (2 * BLOCK * D)
        tl.store(dpk_part + tile, dpk_lo)
        tl.store(dpk_part + BLOCK * D + tile, dpk_hi)
        tl.store(dpq_part + tile, dpq_lo)
        tl.store(dpq_part + BLOCK * D + tile, dpq_hi)


@triton.jit
def _bwd_finish_kernel(
    acc_ptr, out_ptr, groups, n_tokens, heads, w, so_r, so_h, so_w, so_d, scale,
    TOKENS: tl.constexpr, D: tl.constexpr,
):
    """out = scale · Σ_g acc[g] for TOKENS (row, head, position) triples, cast to out's dtype:
    acc is the float32 [groups, rows, heads, w, D] scratch, out any [rows, heads, w, D] view."""
    t = tl.program_id(0) * TOKENS + tl.arange(0, TOKENS)
    d = tl.arange(0, D)
    ok = (t < n_tokens)[:, None]
    offs = t.to(tl.int64)[:, None] * D + d[None, :]
    total = tl.zeros([TOKENS, D], tl.float32)
    for g in range(0, groups):
        total += tl.load(acc_ptr + tl.cast(g, tl.int64) * n_tokens * D + offs, mask=ok, other=0.0)
    r = (t // (heads * w)).to(tl.int64)
    h = (t // w) % heads
    i = t % w
    out_ptrs = out_ptr + (r * so_r + h * so_h + i * so_w)[:, None] + d[None, :] * so_d
    tl.store(out_ptrs, (total * scale).to(out_ptr.dtype.element_ty), mask=ok)


@triton.jit
def _band_table_grad_kernel(
    band_ptr, grad_ptr, n_diag, table_rows, first, scale,
    BLOCK: tl.constexpr, D: tl.constexpr, ROWS: tl.constexpr,
):
    """grad[h, t] = scale · (half 0 of diagonal k + half 1 of diagonal k − 1)[b] for ROWS table
    rows t of head h, with (k, b) = divmod(t − first, BLOCK): the band sums [heads, n_diag,
    2·BLOCK, D] overlap-added into offset blocks, zero outside them, cast to the table's dtype."""
    t = tl.program_id(0) * ROWS + tl.arange(0, ROWS)
    h = tl.program_id(1)
    d = tl.arange(0, D)
    rel = t - first
    k = rel // BLOCK
    b = rel - k * BLOCK
    covered = (rel >= 0) & (t < table_rows)
    lo = ((h * n_diag + k) * 2 * BLOCK + b).to(tl.int64) * D
    hi = ((h * n_diag + k - 1) * 2 * BLOCK + BLOCK + b).to(tl.int64) * D
    total = tl.load(band_ptr + lo[:, None] + d[None, :], mask=(covered & (k < n_diag))[:, None], other=0.0)
    total += tl.load(band_ptr + hi[:, None] + d[None, :], mask=(covered & (k >= 1) & (k <= n_diag))[:, None], other=0.0)
    out = grad_ptr + (h * table_rows + t).to(tl.int64)[:, None] * D + d[None, :]
    tl.store(out, (total * scale).to(grad_ptr.dtype.element_ty), mask=(t < table_rows)[:, None])


# ----------------------------------------------------------------------------------------------
# row_logits forward
# ----------------------------------------------------------------------------------------------


@triton.jit
def _logits_fwd_kernel(
    q_ptr, k_ptr, pq_ptr, pk_ptr, out_ptr,
    sq_r, sq_h, sq_w, sq_d, sk_r, sk_h, sk_w, sk_d, spq_h, spq_t, spq_d, spk_h, spk_t, spk_d,
    so_r, so_i, so_j,
    heads, wq, wk, kv_len, table_rows, scale,
    MASK: tl.constexpr, BLOCK: tl.constexpr, D: tl.constexpr, DT: tl.constexpr, PREC: tl.constexpr,
):
    """Σ_h scale·(q·k + q·pk[j−i] + pq[i−j]·k) of one (row, query tile, key tile), −inf where
    excluded: the three GEMMs accumulate over heads (a GEMM over heads·d), then two gathers."""
    n_qt = tl.cdiv(wq, BLOCK)
    n_kt = tl.cdiv(wk, BLOCK)
    pid = tl.program_id(0)
    n = pid % n_kt
    m = (pid // n_kt) % n_qt
    r = (pid // (n_kt * n_qt)).to(tl.int64)
    p = (table_rows + 1) // 2
    i0 = m * BLOCK
    j0 = n * BLOCK
    i = i0 + tl.arange(0, BLOCK)
    j = j0 + tl.arange(0, BLOCK)
    lo, hi = _key_tiles(i0, wq, kv_len, MASK, BLOCK)
    s = tl.full([BLOCK, BLOCK], float("-inf"), tl.float32)
    if (n >= lo) & (n < hi):  # otherwise every pair of the tile is excluded
        data = tl.zeros([BLOCK, BLOCK], tl.float32)
        g_lo = tl.zeros([BLOCK, BLOCK], tl.float32)
        g_hi = tl.zeros([BLOCK, BLOCK], tl.float32)
        ht_lo = tl.zeros([BLOCK, BLOCK], tl.float32)
        ht_hi = tl.zeros([BLOCK, BLOCK], tl.float32)
        for h in range(heads):
            q = _load_rows(q_ptr + r * sq_r + h * sq_h, i, wq, sq_w, sq_d, D, DT)
            k = _load_rows(k_ptr + r * sk_r + h * sk_h, j, wk, sk_w, sk_d, D, DT)
            pk_lo, pk_hi = _band(pk_ptr + h * spk_h, j0 - i0 - BLOCK + p, table_rows, spk_t, spk_d, BLOCK, D, DT)
            pq_lo, pq_hi = _band(pq_ptr + h * spq_h, i0 - j0 - BLOCK + p, table_rows, spq_t, spq_d, BLOCK, D, DT)
            data = tl.dot(q, tl.trans(k), data, input_precision=PREC)
            g_lo = tl.dot(q, tl.trans(pk_lo), g_lo, input_precision=PREC)
            g_hi = tl.dot(q, tl.trans(pk_hi), g_hi, input_precision=PREC)
            ht_lo = tl.dot(pq_lo, tl.trans(k), ht_lo, input_precision=PREC)
            ht_hi = tl.dot(pq_hi, tl.trans(k), ht_hi, input_precision=PREC)
        s = (data + _skew_rows(g_lo, g_hi, BLOCK) + _skew_cols(ht_lo, ht_hi, BLOCK)) * scale
        s = tl.where(_keep(i[:, None], j[None, :], wq, kv_len, MASK), s, float("-inf"))
    out_ptrs = out_ptr + r * so_r + i[:, None] * so_i + j[None, :] * so_j
    tl.store(out_ptrs, s, mask=(i < wq)[:, None] & (j < wk)[None, :])


# ----------------------------------------------------------------------------------------------
# Host side
# ----------------------------------------------------------------------------------------------


def _alloc(shape, dtype, device) -> torch.Tensor:
    """Every buffer the kernels write (tests replace this to poison them with NaN)."""
    return torch.empty(shape, dtype=dtype, device=device)


def _like_rows(x: torch.Tensor, dtype=None) -> torch.Tensor:
    """A new [R, heads, W, d] tensor stored as [R, W, heads, d] (the model's layout, so that
    merging the heads back is a view)."""
    r, heads, w, d = x.shape
    return _alloc((r, w, heads, d), dtype or x.dtype, x.device).transpose(1, 2)


INTERPRETER_BLOCK = 16  # tile width under TRITON_INTERPRET=1 (any power of two >= 16)
# Backward programs the row chunks and diagonal groups aim at per SM, and the most diagonal
# groups per (row chunk, head) (timed on an H200: bench/results/row_backward_ab.json).
BACKWARD_PROGRAMS_PER_SM = 8
DIAGONAL_GROUPS = 2


def launch_config(dtype: torch.dtype, head_dim: int) -> tuple[int, int, int]:
    """(queries/keys per tile, warps, pipelining stages) of every kernel on the GPU.

    Half precision: 32-wide tiles (measured on an H200 at the model's bf16, d = 16 shape: 1.4×
    faster forward+backward than 64-wide with 8 warps; bench/NOTES.md); at d = 16 one warp and 4
    stages (bench/tune.py on an H200, 2026-12-20: forward 0.43 against 0.72 ms, forward+backward
    2.39 against 3.58 ms with 4 warps / 2 stages), 4 warps / 2 stages at the wider heads, which
    were not timed. float32 spills kilobytes at 32-wide tiles (ptxas, sm_90), so 16-wide ones
    (8 warps at d = 64). bench/row_attention.py and bench/tune.py swap this function to time
    other choices.
    """
    if dtype == torch.float32:
        return 16, 8 if head_dim > 32 else 4, 2
    return (32, 1, 4) if head_dim <= 16 else (32, 4, 2)


class _Config:
    """Launch parameters (launch_config), dtype fed to tl.dot and its precision. The
    interpreter runs INTERPRETER_BLOCK-wide tiles (tests widen them)."""

    def __init__(self, q: torch.Tensor):
        interpret = interpreting()
        self.block, self.num_warps, self.num_stages = launch_config(q.dtype, q.shape[-1])
        if interpret:
            self.block = INTERPRETER_BLOCK
        # The interpreter's bf16 tl.dot is broken: it gets float32 tiles. float32 inputs use
        # 3×TF32 on tensor cores (about float32 accuracy).
        self.dot_dtype = tl.float32 if interpret or q.dtype == torch.float32 else _TL_DTYPES[q.dtype]
        self.precision = "ieee" if interpret else ("tf32x3" if q.dtype == torch.float32 else "tf32")  # tf32: ignored for half inputs

    def constexprs(self, d: int, mask: Optional[str]) -> dict:
        return dict(MASK=MASK_CODES[mask], BLOCK=self.block, D=d, DT=self.dot_dtype, PREC=self.precision,
                    num_warps=self.num_warps, num_stages=self.num_stages)


_TL_DTYPES = {torch.float16: tl.float16, torch.bfloat16: tl.bfloat16, torch.float32: tl.float32}


def _backward_split(rows: int, heads: int, n_diag: int, device: torch.device) -> tuple[int, int]:
    """(rows per backward program, diagonal groups per (row chunk, head)). Row chunks as small
    as filling the GPU allows (each writes one band partial per diagonal); when every row is its
    own program and that is still too few, the diagonals are split into groups, each with its
    own float32 dq/dk/dv scratch (so only then: at stride 1 the scratch is the largest buffer)."""
    if interpreting():
        return min(rows, 2), min(DIAGONAL_GROUPS, n_diag)
    target = BACKWARD_PROGRAMS_PER_SM * torch.cuda.get_device_properties(device).multi_processor_count
    chunks = max(1, min(rows, target // heads))
    rows_per_program = triton.cdiv(rows, chunks)
    groups = 1
    if rows_per_program == 1:
        groups = min(DIAGONAL_GROUPS, n_diag, triton.cdiv(target, rows * heads))
    return rows_per_program, groups


FINISH_TOKENS = 64


def _finish(scratch: torch.Tensor, grad: torch.Tensor, scale: float, num_warps: int) -> None:
    """grad (a [R, heads, W, d] view) = scale · the scratch summed over its diagonal groups."""
    groups, r, heads, w, d = scratch.shape
    n_tokens = r * heads * w
    _bwd_finish_kernel[(triton.cdiv(n_tokens, FINISH_TOKENS),)](
        scratch, grad, groups, n_tokens, heads, w, *grad.stride(), scale, TOKENS=FINISH_TOKENS, D=d,
        num_warps=num_warps)


TABLE_GRAD_ROWS = 32  # table rows per program of _band_table_grad_kernel


def _table_grad(parts: torch.Tensor, table: torch.Tensor, tiles_before: int, block: int,
                scale: float) -> torch.Tensor:
    """Sum the band partials [chunks, heads, n_diag, 2·block, d] into the table gradient,
    deterministically (a torch sum over the chunks, then one kernel). Diagonal u's band starts
    at table row p + (u − tiles_before)·block (p − 1 = the zero offset; tiles_before = the query
    tiles for pk, the key tiles for pq): its halves are the offset blocks u and u + 1 of a run
    starting at p − tiles_before·block."""
    _, heads, n_diag, _, d = parts.shape
    rows = table.shape[1]
    bands = parts.sum(0)
    grad = _alloc((heads, rows, d), table.dtype, table.device)
    first = (rows + 1) // 2 - tiles_before * block
    _band_table_grad_kernel[(triton.cdiv(rows, TABLE_GRAD_ROWS), heads)](
        bands, grad, n_diag, rows, first, scale, BLOCK=block, D=d, ROWS=TABLE_GRAD_ROWS, num_warps=4)
    return grad


def _tables_like(q, pq, pk):
    """The tables in q's dtype (a small copy only when they differ): the kernels read each
    band row once per tile, in the dtype fed to tl.dot."""
    return pq.to(q.dtype), pk.to(q.dtype)


def _strides(*tensors):
    return [s for t in tensors for s in t.stride()]


def _backward(q, k, v, pq, pk, do, out, lse, dl, scale: float, kv_len: int, mask: Optional[str]):
    """Gradients of q, k, (v,) pq, pk. Attention when ``dl`` is None, else row_logits."""
    logits = dl is not None
    r, heads, wq, d = q.shape
    wk = k.shape[2]
    table_rows = pq.shape[1]
    cfg = _Config(q)
    block = cfg.block
    n_qt, n_kt = triton.cdiv(wq, block), triton.cdiv(wk, block)
    qk_scale = scale * LOG2E
    const = cfg.constexprs(d, mask)
    dq = _like_rows(q)
    dk = _like_rows(k)
    if logits:
        # Unused attention inputs: pass q for v/do/lse/delta pointers and zero strides.
        v = do = q
        lse = delta = q.new_empty(0, dtype=torch.float32)
        dv = None
        sdl = dl.stride()
    else:
        delta = _alloc((r, heads, wq), torch.float32, q.device)
        _bwd_delta_kernel[(r * heads * n_qt,)](out, do, delta, *_strides(out, do), heads, wq,
                                               BLOCK=block, D=d, num_warps=cfg.num_warps)
        dv = _like_rows(v)
        dl = q
        sdl = (0, 0, 0)
    pq_c, pk_c = _tables_like(q, pq, pk)
    n_diag = n_qt + n_kt - 1
    rows_per_program, groups = _backward_split(r, heads, n_diag, q.device)
    chunks = triton.cdiv(r, rows_per_program)
    # float32 dq, dk (and dv) scratch; row_logits' kernel is passed dk's for the unused dv.
    acc = [torch.zeros((groups, r, heads, w, d), dtype=torch.float32, device=q.device)
           for w in ((wq, wk) if logits else (wq, wk, wk))]
    if logits:
        acc.append(acc[1])
    parts = [_alloc((chunks, heads, n_diag, 2 * block, d), torch.float32, q.device) for _ in range(2)]
    _bwd_kernel[(chunks * heads * groups,)](
        q, k, v, pq_c, pk_c, do, lse, delta, dl, *acc, parts[0], parts[1],
        *_strides(q, k, v, pq_c, pk_c, do), *sdl,
        r, heads, wq, wk, kv_len, table_rows, qk_scale, rows_per_program, groups, LOGITS=logits, **const)
    for grad, scratch, grad_scale in ((dq, acc[0], scale), (dk, acc[1], scale), (dv, acc[2], 1.0)):
        if grad is not None:
            _finish(scratch, grad, grad_scale, cfg.num_warps)

    dpk = _table_grad(parts[1], pk, n_qt, block, scale)
    dpq = _table_grad(parts[0], pq, n_kt, block, scale)
    return dq, dk, dv, dpq, dpk


def _attention_forward(q, k, v, pq, pk, scale: float, kv_len: int, mask: Optional[str]):
    r, heads, wq, d = q.shape
    cfg = _Config(q)
    out = _like_rows(q)
    lse = _alloc((r, heads, wq), torch.float32, q.device)
    grid = (r * heads * triton.cdiv(wq, cfg.block),)
    pq, pk = _tables_like(q, pq, pk)
    with on_device_of(q):
        _attention_fwd_kernel[grid](
            q, k, v, pq, pk, out, lse, *_strides(q, k, v, pq, pk, out),
            heads, wq, k.shape[2], kv_len, pq.shape[1], scale * LOG2E, **cfg.constexprs(d, mask))
    return out, lse


def _logits_forward(q, k, pq, pk, scale: float, kv_len: int, mask: Optional[str], out=None):
    r, heads, wq, d = q.shape
    wk = k.shape[2]
    cfg = _Config(q)
    if out is None:
        out = _alloc((r, wq, wk), torch.float32, q.device)
    grid = (r * triton.cdiv(wq, cfg.block) * triton.cdiv(wk, cfg.block),)
    pq, pk = _tables_like(q, pq, pk)
    with on_device_of(q):
        _logits_fwd_kernel[grid](
            q, k, pq, pk, out, *_strides(q, k, pq, pk, out),
            heads, wq, wk, kv_len, pq.shape[1], scale, **cfg.constexprs(d, mask))
    return out


# ----------------------------------------------------------------------------------------------
# torch.library registration: one graph node each for torch.compile; eager calls bypass them (FusedOp)
# ----------------------------------------------------------------------------------------------

Tensor = torch.Tensor


@torch.library.custom_op("aau_kernels::row_attention_triton", mutates_args=())
def _row_attention_op(q: Tensor, k: Tensor, v: Tensor, pq: Tensor, pk: Tensor, scale: float, kv_len: int,
                      mask: Optional[str]) -> tuple[Tensor, Tensor]:
    """(output [R, heads, Wq, d], log-sum-exp in log2 units [R, heads, Wq] float32)."""
    return _attention_forward(q, k, v, pq, pk, scale, kv_len, mask)


@_row_attention_op.register_fake
def _(q, k, v, pq, pk, scale, kv_len, mask):
    r, heads, wq, d = q.shape
    return q.new_empty(r, wq, heads, d).transpose(1, 2), q.new_empty(r, heads, wq, dtype=torch.float32)


def _attention_backward(do: Tensor, q: Tensor, k: Tensor, v: Tensor, pq: Tensor, pk: Tensor, out: Tensor,
                        lse: Tensor, scale: float, kv_len: int,
                        mask: Optional[str]) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    with on_device_of(q):
        return _backward(q, k, v, pq, pk, do, out, lse, None, scale, kv_len, mask)


_row_attention_bwd_op = torch.library.custom_op("aau_kernels::row_attention_triton_bwd", mutates_args=())(
    _attention_backward)


@_row_attention_bwd_op.register_fake
def _(do, q, k, v, pq, pk, out, lse, scale, kv_len, mask):
    rows = [t.new_empty(t.shape[0], t.shape[2], t.shape[1], t.shape[3]).transpose(1, 2) for t in (q, k, v)]
    return (*rows, pq.new_empty(pq.shape), pk.new_empty(pk.shape))


def _row_attention_setup(ctx, inputs, output):
    q, k, v, pq, pk, scale, kv_len, mask = inputs
    out, lse = output
    ctx.save_for_backward(q, k, v, pq, pk, out, lse)
    ctx.options = (scale, kv_len, mask)


def _row_attention_grad(ctx, d_out, d_lse):
    q, k, v, pq, pk, out, lse = ctx.saved_tensors
    grads = call_backward(_row_attention_bwd_op, _attention_backward, d_out, q, k, v, pq, pk, out, lse, *ctx.options)
    return (*grads, None, None, None)


_row_attention = FusedOp("RowAttentionTriton", _row_attention_op, _attention_forward, _row_attention_setup,
                         _row_attention_grad)


def _logits(q: Tensor, k: Tensor, pq: Tensor, pk: Tensor, scale: float, kv_len: int, mask: Optional[str]) -> Tensor:
    """_logits_forward without its ``out``: the op's schema."""
    return _logits_forward(q, k, pq, pk, scale, kv_len, mask)


_row_logits_op = torch.library.custom_op("aau_kernels::row_logits_triton", mutates_args=())(_logits)


@_row_logits_op.register_fake
def _(q, k, pq, pk, scale, kv_len, mask):
    return q.new_empty(q.shape[0], q.shape[2], k.shape[2], dtype=torch.float32)


@torch.library.custom_op("aau_kernels::row_logits_triton_out", mutates_args=("out",))
def _row_logits_out_op(q: Tensor, k: Tensor, pq: Tensor, pk: Tensor, out: Tensor, scale: float, kv_len: int,
                       mask: Optional[str]) -> None:
    """row_logits written into ``out`` [R, Wq, Wk] float32 (any strides), e.g. a view of the
    buffer Sinkhorn then overwrites in place."""
    _logits_forward(q, k, pq, pk, scale, kv_len, mask, out)


@_row_logits_out_op.register_fake
def _(q, k, pq, pk, out, scale, kv_len, mask):
    return None


def _logits_backward(dl: Tensor, q: Tensor, k: Tensor, pq: Tensor, pk: Tensor, scale: float, kv_len: int,
                     mask: Optional[str]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    with on_device_of(q):
        dq, dk, _, dpq, dpk = _backward(q, k, None, pq, pk, None, None, None, dl, scale, kv_len, mask)
    return dq, dk, dpq, dpk


_row_logits_bwd_op = torch.library.custom_op("aau_kernels::row_logits_triton_bwd", mutates_args=())(_logits_backward)


@_row_logits_bwd_op.register_fake
def _(dl, q, k, pq, pk, scale, kv_len, mask):
    rows = [t.new_empty(t.shape[0], t.shape[2], t.shape[1], t.shape[3]).transpose(1, 2) for t in (q, k)]
    return (*rows, pq.new_empty(pq.shape), pk.new_empty(pk.shape))


def _row_logits_setup(ctx, inputs, output):
    q, k, pq, pk, scale, kv_len, mask = inputs
    ctx.save_for_backward(q, k, pq, pk)
    ctx.options = (scale, kv_len, mask)


def _row_logits_grad(ctx, d_logits):
    q, k, pq, pk = ctx.saved_tensors
    grads = call_backward(_row_logits_bwd_op, _logits_backward, d_logits, q, k, pq, pk, *ctx.options)
    return (*grads, None, None, None)


_row_logits = FusedOp("RowLogitsTriton", _row_logits_op, _logits, _row_logits_setup, _row_logits_grad)


# ----------------------------------------------------------------------------------------------
# Dispatch
# ----------------------------------------------------------------------------------------------


def row_attention(q, k, v, pq, pk, *, scale: float, kv_len: Optional[int], mask: Optional[str]) -> Tensor:
    # The kernels' running max assumes scale > 0. The logits are linear in (q, pq), so a scale
    # below 0 is its magnitude on (−q, −pq) and scale 0 is scale 1 on zeros (autograd included).
    if scale < 0:
        q, pq, scale = -q, -pq, -scale
    elif scale == 0:
        q, pq, scale = q * 0, pq * 0, 1.0
    kv_len = k.shape[2] if kv_len is None else kv_len
    return _row_attention(q, k, v, pq, pk, scale, kv_len, mask)[0]


def row_logits(q, k, pq, pk, *, scale: float, kv_len: Optional[int], mask: Optional[str]) -> Tensor:
    kv_len = k.shape[2] if kv_len is None else kv_len
    return _row_logits(q, k, pq, pk, scale, kv_len, mask)


def row_logits_out(q, k, pq, pk, out, *, scale: float, kv_len: Optional[int], mask: Optional[str]) -> Tensor:
    kv_len = k.shape[2] if kv_len is None else kv_len
    if direct_launch(q, k, pq, pk, out):
        _logits_forward(q, k, pq, pk, scale, kv_len, mask, out)
        torch.autograd.graph.increment_version(out)  # as the op would: autograd sees the overwrite
    else:
        _row_logits_out_op(q, k, pq, pk, out, scale, kv_len, mask)
    return out


def unsupported(q, *tensors, scale, kv_len, mask) -> Optional[str]:
    """Why this backend cannot serve the call, or None."""
    if q.device.type != "cuda" and not interpreting():
        return f"tensors on {q.device.type}; it needs CUDA (or TRITON_INTERPRET=1)"
    if q.dtype not in DTYPES:
        return f"dtype {q.dtype} (supported: float16, bfloat16, float32)"
    if q.shape[-1] not in HEAD_DIMS:
        return f"head dim {q.shape[-1]} (supported: {HEAD_DIMS})"
    return None


dispatch.register("row_attention", "triton", row_attention, unsupported)
dispatch.register("row_logits", "triton", row_logits, unsupported)
dispatch.register("row_logits_out", "triton", row_logits_out, unsupported)
