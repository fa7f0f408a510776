"""Triton backend of ``sinkhorn`` (SPEC §1.3): a launch a pass forward, replay backward.

Notation (per problem r): Z ``[n+1, m+1]`` is the scores with the dustbin row and column
(phi), ``a = log ν`` (columns), ``b = log μ`` (rows), ``u_0 = v_0 = 0`` and for t = 1..T:
``v_t = a − LSE_i(Z + u_{t−1})``, ``u_t = b − LSE_j(Z + v_t)``; ``log T = Z + u_T + v_T + log(n+m)``.

Forward: T + 1 launches, one a pass, each of ``(R, P)`` programs. Z is walked in strips of
``BLOCK_I`` full-width rows (``BLOCK_J`` ≥ m+1 columns, so v and the column sums are register
vectors); program p of problem r takes a contiguous run of strips. One program a problem gave
only 270 two-warp programs for 132 SMs at stride 2, latency-bound: P is chosen so that all
problems together have about ``FORWARD_PROGRAMS_PER_SM`` programs an SM, at most one a strip.
A pass's column sums need every strip of the problem, so each program writes its partial
column vector to a small float32 scratch ``[2, R, P, 2, m+1]`` (slot t mod 2 for pass t), and
every program of the next launch first reduces the P partials of its problem to the same v
(program 0 saves it): the launch boundary is the barrier. Pass 0
(``_sinkhorn_fwd_first_kernel``) records each score row's live column range — columns outside
``[lo, hi)`` are −inf, so later passes never load them (the model's lower-triangular mask halves
the traffic) — and the partial column LSE of Z (u = 0) as a running max and rescaled sum.
Passes t = 1..T (``_sinkhorn_fwd_pass_kernel``) read Z once each, in the linear domain: per
strip, ``e = exp(Z + u_{t−1} + v_t)`` gives the row masses, so
``u_t = u_{t−1} + b − log(row mass)``, and the same registers ``e · μ_i / row mass`` are the new
plan, whose column sums give ``v_{t+1} = v_t + a − log(column mass)``; the last pass writes
log T. No running max is needed: after a column update every term is ≤ ν_j ≤ 1, a row mass is
≥ μ_i/(n+m) (≥ ν_m/(n+1), the dustbin-column term, when t = 1) and a column mass ≥ ν_j/(n+m),
because every update rescales the previous plan by at least the smallest marginal. One exp per
element and pass. Saved for the backward: ``u_t, v_t`` for t = 0..T, the live column ranges
— O(R·(n+m)·T) memory — and log T itself, from which the backward rebuilds
``Z = log T − u_T − v_T − log(n+m)``: the caller holds log T anyway (the loss reads it), so
the scores, a second tensor of the same size, are not kept.

Backward, the exact gradient of the unrolled loop. With the softmaxes of the two updates
``P^u_t = exp(Z + u_t + v_t − b)`` (over j) and ``P^v_t = exp(Z + u_{t−1} + v_t − a)`` (over i):
``du_T = Σ_j G``, ``dv_T = Σ_i G − Σ_i du_T P^u_T``, and for t = T..2
``du_{t−1} = −Σ_j dv_t P^v_t``, ``dv_{t−1} = −Σ_i du_{t−1} P^u_{t−1}``; finally
``dZ = G − Σ_t (du_t P^u_t + dv_t P^v_t)``. ``_sinkhorn_bwd_replay_kernel`` (one program per
problem) computes the du, dv vectors in T passes over Z, using
``P^u_{t−1} = P^v_t · exp(v_{t−1} − v_t + a) / μ_i`` so each pass needs one exp per element.
``_sinkhorn_bwd_scores_kernel`` (one program per tile) writes dS once:
``dZ = G − Σ_t P^v_t · (dv_t + du_t · exp(u_t − u_{t−1} − b) · ν_j)``; tiles outside the live
ranges hold −inf scores, where dS = G. The dustbin entries of dZ, summed per program and then
by ``torch.sum``, give d phi deterministically (no atomics).

All statistics are float32; scores may be float32, float16 or bfloat16 (read as float32).
"""
from __future__ import annotations

import math
from typing import Optional

import torch
import triton
import triton.language as tl
from triton.language.extra import libdevice

from .. import dispatch
from ..triton_common import FusedOp, call_backward, direct_launch, interpreting, on_device_of

LOG2E = tl.constexpr(1.4426950408889634)
LN2 = tl.constexpr(0.6931471805599453)
# Elements of one full-width strip of the row kernels and per thread (so 2 warps for 2048), and
# the tile of the score-gradient kernel. Small programs, many of them: each strip waits on its
# score loads, so more programs an SM hide more of that latency. bench/tune.py sweeps them; on
# an H200 (2026-12-23, s2 scores, graph replay, one forward program a problem) this setting ran
# the forward in 1.63 ms and forward+backward in 4.10 against 1.77 and 4.79 for the earlier
# 4096 / 16 / 1 / (16, 128).
STRIP_ELEMS = 2048
ELEMS_PER_THREAD = 32
# Software-pipelining stages of the strip loops (1: none): 2 or 3 stage the next strips' scores
# in shared memory with cp.async while the current one is reduced (3: 13 % faster forward than
# 1 at the setting above).
STRIP_STAGES = 3
SCORE_TILE = (64, 64)
# Forward programs an SM, spread over the problems (each takes a contiguous run of strips): one
# program per problem left 270 two-warp programs for 132 SMs at stride 2, latency-bound. 8
# gives stride 2 four programs a problem (untimed; bench/tune.py sweeps it).
FORWARD_PROGRAMS_PER_SM = 8
MAX_COLUMNS = 8192  # m + 1 beyond this would need a column-tiled row pass
# Kernels are built for the interpreter when TRITON_INTERPRET=1 is set at import time.
INTERPRETING = interpreting()
_INTERPRETED = tl.constexpr(INTERPRETING)


@triton.jit
def _log2(x):
    """log2 on the special-function unit (lg2.approx, relative error ~2⁻²²): the accurate
    libdevice log costs ~25 instructions per row and strip. The interpreter has no libdevice."""
    if _INTERPRETED:
        return tl.log2(x)
    else:
        return libdevice.fast_log2f(x)


@triton.jit
def _log_marginal(index, size, log_dustbin_mass, log_total):
    """log μ (or log ν): −log(n+m) for index < size, log(dustbin mass/(n+m)) at size, 0 beyond."""
    return tl.where(index < size, -log_total, tl.where(index == size, log_dustbin_mass - log_total, 0.0))


@triton.jit
def _load_z(s_row, stride_i, stride_j, rows, cols, n, m, lo, hi, phi):
    """Z on rows × cols: scores inside [0, n) × [lo, hi), phi on the dustbin row and column,
    −inf elsewhere (columns outside the live range are −inf in the scores; padding).
    Masks and selects are built from row and column vectors, one select per element each."""
    live = (cols >= lo) & (cols < hi) & (cols < m)
    z = tl.load(s_row + rows[:, None] * stride_i + cols[None, :] * stride_j,
                mask=(rows < n)[:, None] & live[None, :], other=float("-inf")).to(tl.float32)
    z = tl.where((cols == m)[None, :], tl.where(rows <= n, phi, float("-inf"))[:, None], z)
    return tl.where((rows == n)[:, None], tl.where(cols <= m, phi, float("-inf"))[None, :], z)


@triton.jit
def _load_z_of_plan(plan_row, stride_i, stride_j, rows, cols, n, m, lo, hi, phi, u_last, v_last, log_nm):
    """Z rebuilt from the forward's output: Z = log T − u_T,i − v_T,j − log(n+m) on the scores
    (float32 rounding of the potentials only), phi and −inf as in ``_load_z``. The backward
    keeps log T, which its caller holds anyway, instead of a second copy of the scores."""
    z = _load_z(plan_row, stride_i, stride_j, rows, cols, n, m, lo, hi, phi)
    scored = (rows < n)[:, None] & (cols < m)[None, :]
    return tl.where(scored, z - (u_last + log_nm)[:, None] - v_last[None, :], z)


@triton.jit
def _live_ranges(live_row, rows, n, m):
    """The rows' live column ranges [lo, hi) as two vectors ([m, 0) for rows past the scores)."""
    return (tl.load(live_row + rows * 2, mask=rows < n, other=m),
            tl.load(live_row + rows * 2 + 1, mask=rows < n, other=0))


@triton.jit
def _live_union(lo_rows, hi_rows):
    """The union of live column ranges, widened to multiples of 16 columns so that the masked
    loads stay 16-byte vectors (the extra columns are −inf in the scores); empty when every row
    is dead."""
    return (tl.min(lo_rows, 0) // 16) * 16, ((tl.max(hi_rows, 0) + 15) // 16) * 16


@triton.jit
def _live_columns(live_row, rows, n, m):
    """The union of the rows' live column ranges (``_live_union`` of ``_live_ranges``)."""
    lo_rows, hi_rows = _live_ranges(live_row, rows, n, m)
    return _live_union(lo_rows, hi_rows)


@triton.jit
def _store_log_plan(out_row, stride_oi, stride_oj, z, u, v, rows, cols, n, m, log_nm, best_row,
                    WRITE_BEST: tl.constexpr):
    """log T = Z + u_i + v_j + log(n+m) on rows × cols (padding masked); with ``WRITE_BEST``
    also each score row's argmax over the score columns j < m (first of equal maxima), from
    the registers just stored: the regression head's argmax without a second read of log T."""
    log_plan = z + u[:, None] + v[None, :] + log_nm
    tl.store(out_row + rows[:, None] * stride_oi + cols[None, :] * stride_oj, log_plan,
             mask=(rows <= n)[:, None] & (cols <= m)[None, :])
    if WRITE_BEST:
        best = tl.argmax(tl.where((cols < m)[None, :], log_plan, float("-inf")), 1, tie_break_left=True)
        tl.store(best_row + rows, best.to(tl.int64), mask=rows < n)


@triton.jit
def _problem_partials(part_ptr, slot, r, m):
    """Problem r's column partials in ``slot`` (a pass's parity) of the [2, R, P, 2, m+1]
    scratch: program q's k-th vector at ``+ (2q + k)·(m+1)``."""
    return part_ptr + (slot * tl.num_programs(0) + r) * tl.num_programs(1) * 2 * (m + 1)


@triton.jit
def _problem_state(u_ptr, v_ptr, live_ptr, phi_ptr, r, n, m, iters, BLOCK_I: tl.constexpr, BLOCK_J: tl.constexpr):
    """Problem r's saved rows (u_t at ``u_row + t·(n+1)``, v_t at ``v_row + t·(m+1)``, [lo, hi)
    per score row at ``live_row``, [m, 0) if dead), phi, and a strip's row and column offsets
    with the columns' mask."""
    cols = tl.arange(0, BLOCK_J)
    return (u_ptr + r * (iters + 1) * (n + 1), v_ptr + r * (iters + 1) * (m + 1), live_ptr + r * n * 2,
            tl.load(phi_ptr).to(tl.float32), tl.arange(0, BLOCK_I), cols, cols <= m)


@triton.jit
def _program_strips(strips_per_program, n, BLOCK_I: tl.constexpr):
    """The forward program's contiguous run [first, last) of its problem's ⌈(n+1)/BLOCK_I⌉ strips."""
    first = tl.program_id(1) * strips_per_program
    return first, tl.minimum(first + strips_per_program, (n + BLOCK_I) // BLOCK_I)


@triton.jit
def _sinkhorn_fwd_first_kernel(
    s_ptr, phi_ptr, out_ptr, u_ptr, v_ptr, live_ptr, part_ptr, best_ptr,
    n, m, iters, strips_per_program, log_nm,
    stride_sr, stride_si, stride_sj, stride_or, stride_oi, stride_oj,
    BLOCK_I: tl.constexpr, BLOCK_J: tl.constexpr, STAGES: tl.constexpr, WRITE_BEST: tl.constexpr,
):
    """Pass 0 (u_0 = v_0 = 0) on program p's strips of problem r: the live column range of
    each score row, u_0 and the partial column LSE of Z (running max, rescaled sum) into
    slot 0 of the scratch; log T itself when T = 0."""
    r = tl.program_id(0).to(tl.int64)
    p = tl.program_id(1)
    s_row = s_ptr + r * stride_sr
    out_row = out_ptr + r * stride_or
    best_row = best_ptr + r * n
    u_row, v_row, live_row, phi, strip, cols, col_ok = _problem_state(u_ptr, v_ptr, live_ptr, phi_ptr, r, n, m, iters,
                                                                      BLOCK_I, BLOCK_J)
    first, last = _program_strips(strips_per_program, n, BLOCK_I)

    v = tl.zeros([BLOCK_J], tl.float32)
    if p == 0:
        tl.store(v_row + cols, v, mask=col_ok)
    # The dustbin row puts phi in every column, so phi bounds every program's column max from
    # below: a finite starting max (no −inf − −inf), also for programs without that row.
    col_max = tl.zeros([BLOCK_J], tl.float32) + phi
    col_sum = tl.zeros([BLOCK_J], tl.float32)
    for s in tl.range(first, last, num_stages=STAGES):
        rows = s * BLOCK_I + strip
        z = _load_z(s_row, stride_si, stride_sj, rows, cols, n, m, 0, m, phi)
        live = (z != float("-inf")) & (rows[:, None] < n) & (cols[None, :] < m)
        tl.store(live_row + rows * 2, tl.min(tl.where(live, cols[None, :], m), 1), mask=rows < n)
        tl.store(live_row + rows * 2 + 1, tl.max(tl.where(live, cols[None, :] + 1, 0), 1), mask=rows < n)
        u = tl.zeros([BLOCK_I], tl.float32)
        tl.store(u_row + rows, u, mask=rows <= n)
        if iters == 0:
            _store_log_plan(out_row, stride_oi, stride_oj, z, u, v, rows, cols, n, m, log_nm, best_row, WRITE_BEST)
        else:
            new_max = tl.maximum(col_max, tl.max(z, 0))
            col_sum = (col_sum * tl.exp2((col_max - new_max) * LOG2E)
                       + tl.sum(tl.exp2((z - new_max[None, :]) * LOG2E), 0))
            col_max = new_max
    if iters > 0:
        mine = _problem_partials(part_ptr, 0, r, m) + p * 2 * (m + 1)
        tl.store(mine + cols, col_max, mask=col_ok)
        tl.store(mine + (m + 1) + cols, col_sum, mask=col_ok)


@triton.jit
def _sinkhorn_fwd_pass_kernel(
    s_ptr, phi_ptr, out_ptr, u_ptr, v_ptr, live_ptr, part_ptr, best_ptr,
    n, m, iters, t, strips_per_program, log_n, log_m, log_nm,
    stride_sr, stride_si, stride_sj, stride_or, stride_oi, stride_oj,
    BLOCK_I: tl.constexpr, BLOCK_J: tl.constexpr, STAGES: tl.constexpr, LAST: tl.constexpr,
    WRITE_BEST: tl.constexpr,
):
    """Pass t ≥ 1 on program p's strips of problem r: v_t from the last pass's column partials
    of all the problem's programs, then per strip the row update u_t and either the partial
    column mass of the new plan (into slot t mod 2) or, in the last pass (t = T), log T."""
    r = tl.program_id(0).to(tl.int64)
    p = tl.program_id(1)
    programs = tl.num_programs(1)
    s_row = s_ptr + r * stride_sr
    out_row = out_ptr + r * stride_or
    best_row = best_ptr + r * n
    u_row, v_row, live_row, phi, strip, cols, col_ok = _problem_state(u_ptr, v_ptr, live_ptr, phi_ptr, r, n, m, iters,
                                                                      BLOCK_I, BLOCK_J)
    log_nu = _log_marginal(cols, m, log_n, log_nm)
    first, last = _program_strips(strips_per_program, n, BLOCK_I)

    # v_t, the same in every program of the problem (program 0 saves it). t = 1: the column
    # LSE of Z from pass 0's running maxima and rescaled sums; t > 1: from the column masses
    # of the last pass's plan, v_t = v_{t−1} + a − log(column mass).
    parts = _problem_partials(part_ptr, (t - 1) % 2, r, m)
    if t == 1:
        col_max = tl.zeros([BLOCK_J], tl.float32) + phi
        col_sum = tl.zeros([BLOCK_J], tl.float32)
        for q in range(programs):
            part_max = tl.load(parts + q * 2 * (m + 1) + cols, mask=col_ok, other=phi)
            part_sum = tl.load(parts + (q * 2 + 1) * (m + 1) + cols, mask=col_ok, other=0.0)
            new_max = tl.maximum(col_max, part_max)
            col_sum = (col_sum * tl.exp2((col_max - new_max) * LOG2E)
                       + part_sum * tl.exp2((part_max - new_max) * LOG2E))
            col_max = new_max
        v = tl.where(col_ok, log_nu - col_max - _log2(tl.where(col_ok, col_sum, 1.0)) * LN2, 0.0)
    else:
        col_mass = tl.zeros([BLOCK_J], tl.float32)
        for q in range(programs):
            col_mass += tl.load(parts + q * 2 * (m + 1) + cols, mask=col_ok, other=0.0)
        v_prev = tl.load(v_row + (t - 1) * (m + 1) + cols, mask=col_ok, other=0.0)
        v = tl.where(col_ok, v_prev + log_nu - _log2(tl.where(col_ok, col_mass, 1.0)) * LN2, 0.0)
    if p == 0:
        tl.store(v_row + t * (m + 1) + cols, v, mask=col_ok)

    # Row update u_t = u_{t−1} + b − log(row mass of exp(Z + u_{t−1} + v_t)); the new plan
    # exp(Z + u_t + v_t) = e · μ_i / row_mass (bounds in the module docstring: no running max
    # needed), whose column sums accumulate per element and reduce once per program.
    # Strip s + 1's scores and strip s + 2's live ranges load while strip s is reduced. Rows
    # past this program's strips read as dead, so no score of another program's strips is
    # loaded: no bytes spent on them, and in place that program may have overwritten them.
    end = tl.minimum(n, last * BLOCK_I)
    col_acc = tl.zeros([BLOCK_I, BLOCK_J], tl.float32)
    v2 = v * LOG2E
    rows = first * BLOCK_I + strip
    lo, hi = _live_columns(live_row, rows, end, m)
    z_next = _load_z(s_row, stride_si, stride_sj, rows, cols, n, m, lo, hi, phi)
    lo_rows, hi_rows = _live_ranges(live_row, rows + BLOCK_I, end, m)
    for s in tl.range(first, last, num_stages=STAGES):
        rows = s * BLOCK_I + strip
        row_ok = rows <= n
        z = z_next
        lo, hi = _live_union(lo_rows, hi_rows)
        z_next = _load_z(s_row, stride_si, stride_sj, rows + BLOCK_I, cols, n, m, lo, hi, phi)
        lo_rows, hi_rows = _live_ranges(live_row, rows + 2 * BLOCK_I, end, m)
        log_mu = _log_marginal(rows, n, log_m, log_nm)
        u_prev = tl.load(u_row + (t - 1) * (n + 1) + rows, mask=row_ok, other=0.0)
        e = tl.exp2(z * LOG2E + (u_prev * LOG2E)[:, None] + v2[None, :])
        row_mass = tl.where(row_ok, tl.sum(e, 1), 1.0)
        step2 = log_mu * LOG2E - _log2(row_mass)  # (u_t − u_{t−1}) · log2(e)
        u = u_prev + step2 * LN2
        tl.store(u_row + t * (n + 1) + rows, u, mask=row_ok)
        if LAST:
            _store_log_plan(out_row, stride_oi, stride_oj, z, u, v, rows, cols, n, m, log_nm, best_row, WRITE_BEST)
        else:
            col_acc += e * tl.where(row_ok, tl.exp2(step2), 0.0)[:, None]  # e · μ_i / row_mass
    if not LAST:
        mine = _problem_partials(part_ptr, t % 2, r, m) + p * 2 * (m + 1)
        tl.store(mine + cols, tl.sum(col_acc, 0), mask=col_ok)


@triton.jit
def _sinkhorn_bwd_replay_kernel(
    plan_ptr, phi_ptr, g_ptr, u_ptr, v_ptr, live_ptr, du_ptr, dv_ptr,
    n, m, iters, log_n, log_m, log_nm,
    stride_pr, stride_pi, stride_pj, stride_gr, stride_gi, stride_gj,
    BLOCK_I: tl.constexpr, BLOCK_J: tl.constexpr, STAGES: tl.constexpr,
):
    """du_t, dv_t for t = T..1 (stored at index t − 1), walking the iterations backwards."""
    r = tl.program_id(0).to(tl.int64)
    plan_row = plan_ptr + r * stride_pr
    g_row = g_ptr + r * stride_gr
    u_row, v_row, live_row, phi, strip, cols, col_ok = _problem_state(u_ptr, v_ptr, live_ptr, phi_ptr, r, n, m, iters,
                                                                      BLOCK_I, BLOCK_J)
    du_row = du_ptr + r * iters * (n + 1)
    dv_row = dv_ptr + r * iters * (m + 1)
    log_nu = _log_marginal(cols, m, log_n, log_nm)
    num_strips = (n + BLOCK_I) // BLOCK_I  # ⌈(n + 1) / BLOCK_I⌉

    # t = T: log T = Z + u_T + v_T + c gives du_T = Σ_j G and dv_T = Σ_i G − Σ_i du_T P^u_T.
    v_last = tl.load(v_row + iters * (m + 1) + cols, mask=col_ok, other=0.0)
    v = v_last
    dv_acc = tl.zeros([BLOCK_I, BLOCK_J], tl.float32)  # column sums reduce once per pass
    for s in tl.range(0, num_strips, num_stages=STAGES):
        rows = s * BLOCK_I + strip
        row_ok = rows <= n
        lo, hi = _live_columns(live_row, rows, n, m)
        u = tl.load(u_row + iters * (n + 1) + rows, mask=row_ok, other=0.0)
        z = _load_z_of_plan(plan_row, stride_pi, stride_pj, rows, cols, n, m, lo, hi, phi, u, v_last, log_nm)
        g = tl.load(g_row + rows[:, None] * stride_gi + cols[None, :] * stride_gj,
                    mask=row_ok[:, None] & col_ok[None, :], other=0.0).to(tl.float32)
        log_mu = _log_marginal(rows, n, log_m, log_nm)
        du = tl.sum(g, 1)
        p_u = tl.exp2((z + (u - log_mu)[:, None] + v[None, :]) * LOG2E)
        dv_acc += g - du[:, None] * p_u
        tl.store(du_row + (iters - 1) * (n + 1) + rows, du, mask=row_ok)
    dv = tl.sum(dv_acc, 0)
    tl.store(dv_row + (iters - 1) * (m + 1) + cols, dv, mask=col_ok)

    # t = T..2: u_{t−1} only feeds v_t, v_{t−1} only feeds u_{t−1}. Per strip, the row
    # reduction with dv_t gives du_{t−1} for its rows, which at once feeds the column
    # reduction for dv_{t−1}; P^u_{t−1} = P^v_t · col_mass_j / μ_i with
    # col_mass = exp(v_{t−1} − v_t + a), the forward's column mass (in [1/(n+m)², 1]).
    for k in range(1, iters):
        t = iters + 1 - k
        v_prev = tl.load(v_row + (t - 1) * (m + 1) + cols, mask=col_ok, other=0.0)
        col_mass = tl.where(col_ok, tl.exp2((v_prev - v + log_nu) * LOG2E), 0.0)
        dv_acc = tl.zeros([BLOCK_I, BLOCK_J], tl.float32)
        for s in tl.range(0, num_strips, num_stages=STAGES):
            rows = s * BLOCK_I + strip
            row_ok = rows <= n
            lo, hi = _live_columns(live_row, rows, n, m)
            u_last = tl.load(u_row + iters * (n + 1) + rows, mask=row_ok, other=0.0)
            z = _load_z_of_plan(plan_row, stride_pi, stride_pj, rows, cols, n, m, lo, hi, phi, u_last, v_last, log_nm)
            u_prev = tl.load(u_row + (t - 1) * (n + 1) + rows, mask=row_ok, other=0.0)
            log_mu = _log_marginal(rows, n, log_m, log_nm)
            p_v = tl.exp2((z + u_prev[:, None] + (v - log_nu)[None, :]) * LOG2E)
            du = -tl.sum(dv[None, :] * p_v, 1)
            tl.store(du_row + (t - 2) * (n + 1) + rows, du, mask=row_ok)
            dv_acc += (du * tl.exp2(-log_mu * LOG2E))[:, None] * p_v
        dv = -col_mass * tl.sum(dv_acc, 0)
        tl.store(dv_row + (t - 2) * (m + 1) + cols, dv, mask=col_ok)
        v = v_prev


@triton.jit
def _sinkhorn_bwd_scores_kernel(
    plan_ptr, phi_ptr, g_ptr, u_ptr, v_ptr, live_ptr, du_ptr, dv_ptr, ds_ptr, dphi_ptr,
    n, m, iters, log_n, log_m, log_nm,
    stride_pr, stride_pi, stride_pj, stride_gr, stride_gi, stride_gj,
    TILE_I: tl.constexpr, TILE_J: tl.constexpr,
):
    """dS on one TILE_I × TILE_J tile; the tile's d phi partial sum (dustbin entries of dZ)."""
    num_row_tiles = (n + TILE_I) // TILE_I  # ⌈(n + 1) / TILE_I⌉
    pid = tl.program_id(0)
    tile_j = tl.program_id(1)
    r = (pid // num_row_tiles).to(tl.int64)
    row0 = (pid % num_row_tiles) * TILE_I
    rows = row0 + tl.arange(0, TILE_I)
    cols = tile_j * TILE_J + tl.arange(0, TILE_J)
    row_ok = rows <= n
    col_ok = cols <= m
    g = tl.load(g_ptr + r * stride_gr + rows[:, None] * stride_gi + cols[None, :] * stride_gj,
                mask=row_ok[:, None] & col_ok[None, :], other=0.0).to(tl.float32)
    lo, hi = _live_columns(live_ptr + r * n * 2, rows, n, m)
    has_scores = (tile_j * TILE_J < hi) & ((tile_j + 1) * TILE_J > lo)
    has_dustbin = (row0 + TILE_I > n) | ((tile_j + 1) * TILE_J > m)
    if has_scores | has_dustbin:
        phi = tl.load(phi_ptr).to(tl.float32)
        u_row = u_ptr + r * (iters + 1) * (n + 1)
        v_row = v_ptr + r * (iters + 1) * (m + 1)
        u_last = tl.load(u_row + iters * (n + 1) + rows, mask=row_ok, other=0.0)
        v_last = tl.load(v_row + iters * (m + 1) + cols, mask=col_ok, other=0.0)
        z = _load_z_of_plan(plan_ptr + r * stride_pr, stride_pi, stride_pj, rows, cols, n, m, lo, hi, phi,
                            u_last, v_last, log_nm)
        log_mu = _log_marginal(rows, n, log_m, log_nm)
        log_nu = _log_marginal(cols, m, log_n, log_nm)
        nu = tl.exp2(log_nu * LOG2E)
        du_row = du_ptr + r * iters * (n + 1)
        dv_row = dv_ptr + r * iters * (m + 1)
        z2 = z * LOG2E
        u_prev = tl.load(u_row + rows, mask=row_ok, other=0.0)
        acc = tl.zeros([TILE_I, TILE_J], tl.float32)
        for t in range(1, iters + 1):
            u = tl.load(u_row + t * (n + 1) + rows, mask=row_ok, other=0.0)
            v = tl.load(v_row + t * (m + 1) + cols, mask=col_ok, other=0.0)
            du = tl.load(du_row + (t - 1) * (n + 1) + rows, mask=row_ok, other=0.0)
            dv = tl.load(dv_row + (t - 1) * (m + 1) + cols, mask=col_ok, other=0.0)
            p_v = tl.exp2(z2 + (u_prev * LOG2E)[:, None] + ((v - log_nu) * LOG2E)[None, :])
            # du_t P^u_t = p_v · du_t · exp(u_t − u_{t−1} − b) · ν_j
            du_over_pv = du * tl.exp2((u - u_prev - log_mu) * LOG2E)
            acc += p_v * (dv[None, :] + du_over_pv[:, None] * nu[None, :])
            u_prev = u
        dz = g - acc
    else:
        dz = g  # −inf scores: only log T = Z + u + v + c depends on them
    scored = (rows[:, None] < n) & (cols[None, :] < m)
    tl.store(ds_ptr + r * n * m + rows[:, None] * m + cols[None, :], dz.to(ds_ptr.dtype.element_ty), mask=scored)
    dustbin = row_ok[:, None] & col_ok[None, :] & ~scored
    tl.store(dphi_ptr + pid * tl.num_programs(1) + tile_j, tl.sum(tl.sum(tl.where(dustbin, dz, 0.0), 1), 0))


def _empty(shape, dtype, device) -> torch.Tensor:
    """Allocation of every kernel output (tests poison it to catch unwritten elements)."""
    return torch.empty(shape, dtype=dtype, device=device)


def _num_warps(elements: int) -> int:
    """ELEMS_PER_THREAD elements per thread, 1 to 16 warps."""
    return max(1, min(16, elements // (32 * ELEMS_PER_THREAD)))


def _blocks(n: int, m: int) -> tuple[int, int, int]:
    """(BLOCK_I, BLOCK_J, num_warps) of the row kernels: full-width strips of STRIP_ELEMS."""
    block_j = triton.next_power_of_2(m + 1)
    block_i = max(1, min(STRIP_ELEMS // block_j, triton.next_power_of_2(n + 1)))
    return block_i, block_j, _num_warps(block_i * block_j)


def _strips_per_program(r: int, num_strips: int, device: torch.device) -> int:
    """Strips of one forward program: about FORWARD_PROGRAMS_PER_SM programs an SM (132 SMs
    off CUDA) over all r problems, from one program a problem to one a strip."""
    sms = torch.cuda.get_device_properties(device).multi_processor_count if device.type == "cuda" else 132
    programs = max(1, min(num_strips, triton.cdiv(FORWARD_PROGRAMS_PER_SM * sms, max(r, 1))))
    return triton.cdiv(num_strips, programs)


def _logs(n: int, m: int) -> tuple[float, float, float]:
    return math.log(n), math.log(m), math.log(n + m)


def _forward_into(scores: torch.Tensor, phi: torch.Tensor, log_plan: torch.Tensor, iters: int,
                  best: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Writes log T of ``scores`` into ``log_plan`` (which may be the scores' own buffer, see
    ``sinkhorn_inplace``), and into ``best`` (contiguous int64 [R, n]) each score row's argmax;
    returns the potentials and live ranges the backward needs."""
    r, n, m = scores.shape
    device = scores.device
    with on_device_of(scores):
        u = _empty((r, iters + 1, n + 1), torch.float32, device)
        v = _empty((r, iters + 1, m + 1), torch.float32, device)
        live = _empty((r, n, 2), torch.int32, device)
        block_i, block_j, num_warps = _blocks(n, m)
        num_strips = triton.cdiv(n + 1, block_i)
        strips = _strips_per_program(r, num_strips, device)
        grid = (r, triton.cdiv(num_strips, strips))  # no program without strips
        partials = _empty((2, *grid, 2, m + 1), torch.float32, device)
        tensors = (scores, phi, log_plan, u, v, live, partials, live if best is None else best)
        strides = (*scores.stride(), *log_plan.stride())
        blocks = dict(BLOCK_I=block_i, BLOCK_J=block_j, STAGES=STRIP_STAGES, WRITE_BEST=best is not None,
                      num_warps=num_warps)
        _sinkhorn_fwd_first_kernel[grid](*tensors, n, m, iters, strips, math.log(n + m), *strides, **blocks)
        for t in range(1, iters + 1):  # a launch a pass: each reads the column partials of all the last's programs
            _sinkhorn_fwd_pass_kernel[grid](*tensors, n, m, iters, t, strips, *_logs(n, m), *strides,
                                            LAST=t == iters, **blocks)
    return u, v, live


def _forward(scores: torch.Tensor, phi: torch.Tensor, iters: int):
    r, n, m = scores.shape
    log_plan = _empty((r, n + 1, m + 1), torch.float32, scores.device)
    return (log_plan, *_forward_into(scores, phi, log_plan, iters))


@torch.library.custom_op("aau_kernels::sinkhorn_triton_fwd", mutates_args=())
def sinkhorn_fwd(scores: torch.Tensor, phi: torch.Tensor,
                 iters: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """log T ``[R, n+1, m+1]``, potentials u ``[R, T+1, n+1]``, v ``[R, T+1, m+1]`` and the live
    column range ``[R, n, 2]`` (int32 [lo, hi)) of every score row."""
    return _forward(scores, phi, iters)


@torch.library.custom_op("aau_kernels::sinkhorn_triton_inplace", mutates_args=("plan", "best"))
def sinkhorn_inplace(plan: torch.Tensor, phi: torch.Tensor, iters: int, best: Optional[torch.Tensor]) -> None:
    """``plan`` [R, n+1, m+1] float32 holds the scores in ``plan[:, :n, :m]``; overwritten with
    log T (and ``best``, if not None, with the rows' argmax). Safe in place: the forward's last
    pass reads each strip of scores once, then writes that strip of log T in the same program,
    and no other program reads the strip. ``best`` has no default: torch 2.10–2.11 index the
    arguments of a mutated one that was left out (pytorch/pytorch#176078)."""
    _forward_into(plan[:, :-1, :-1], phi, plan, iters, best)


@sinkhorn_inplace.register_fake
def _(plan, phi, iters, best):
    return None


@sinkhorn_fwd.register_fake
def _(scores, phi, iters):
    r, n, m = scores.shape
    f32 = dict(dtype=torch.float32, device=scores.device)
    return (scores.new_empty((r, n + 1, m + 1), **f32), scores.new_empty((r, iters + 1, n + 1), **f32),
            scores.new_empty((r, iters + 1, m + 1), **f32), scores.new_empty((r, n, 2), dtype=torch.int32))


def _backward(grad: torch.Tensor, log_plan: torch.Tensor, phi: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
              live: torch.Tensor, iters: int, scores_dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients w.r.t. the scores (``scores_dtype``) and phi (shape and dtype of phi), from the
    forward's log T (the scores are rebuilt from it and the potentials)."""
    r, n, m = log_plan.shape[0], log_plan.shape[1] - 1, log_plan.shape[2] - 1
    device = log_plan.device
    with on_device_of(log_plan):
        du = _empty((r, iters, n + 1), torch.float32, device)
        dv = _empty((r, iters, m + 1), torch.float32, device)
        block_i, block_j, num_warps = _blocks(n, m)
        args = (n, m, iters, *_logs(n, m), *log_plan.stride(), *grad.stride())
        if iters > 0:
            _sinkhorn_bwd_replay_kernel[(r,)](
                log_plan, phi, grad, u, v, live, du, dv, *args,
                BLOCK_I=block_i, BLOCK_J=block_j, STAGES=STRIP_STAGES, num_warps=num_warps,
            )
        tile_i = min(SCORE_TILE[0], triton.next_power_of_2(n + 1))
        tile_j = min(SCORE_TILE[1], triton.next_power_of_2(m + 1))
        grid = (r * triton.cdiv(n + 1, tile_i), triton.cdiv(m + 1, tile_j))
        d_scores = _empty((r, n, m), scores_dtype, device)
        d_phi_parts = _empty(grid, torch.float32, device)
        _sinkhorn_bwd_scores_kernel[grid](
            log_plan, phi, grad, u, v, live, du, dv, d_scores, d_phi_parts, *args,
            TILE_I=tile_i, TILE_J=tile_j, num_warps=_num_warps(tile_i * tile_j),
        )
        return d_scores, d_phi_parts.sum().to(phi.dtype).reshape(phi.shape)


sinkhorn_bwd = torch.library.custom_op("aau_kernels::sinkhorn_triton_bwd", mutates_args=())(_backward)


@sinkhorn_bwd.register_fake
def _(grad, log_plan, phi, u, v, live, iters, scores_dtype):
    r, n1, m1 = log_plan.shape
    return log_plan.new_empty((r, n1 - 1, m1 - 1), dtype=scores_dtype), torch.empty_like(phi)


def _setup_context(ctx, inputs, output):
    scores, phi, iters = inputs
    log_plan, u, v, live = output
    ctx.save_for_backward(log_plan, phi, u, v, live)
    ctx.mark_non_differentiable(u, v, live)
    ctx.iters, ctx.scores_dtype = iters, scores.dtype


def _autograd_backward(ctx, grad, _grad_u, _grad_v, _grad_live):
    log_plan, phi, u, v, live = ctx.saved_tensors
    d_scores, d_phi = call_backward(sinkhorn_bwd, _backward, grad, log_plan, phi, u, v, live, ctx.iters,
                                    ctx.scores_dtype)
    return d_scores, d_phi, None


_sinkhorn = FusedOp("SinkhornTriton", sinkhorn_fwd, _forward, _setup_context, _autograd_backward)


def sinkhorn(scores: torch.Tensor, phi: torch.Tensor, *, iters: int) -> torch.Tensor:
    return _sinkhorn(scores, phi, iters)[0]


def sinkhorn_(plan: torch.Tensor, phi: torch.Tensor, *, iters: int, best: Optional[torch.Tensor] = None) -> torch.Tensor:
    written = (plan,) if best is None else (plan, best)
    if direct_launch(phi, *written):
        _forward_into(plan[:, :-1, :-1], phi, plan, iters, best)
        for t in written:
            torch.autograd.graph.increment_version(t)  # as the op would: autograd sees the overwrite
    else:
        sinkhorn_inplace(plan, phi, iters, best)
    return plan


def unsupported(scores: torch.Tensor, phi: torch.Tensor, *, iters: int) -> Optional[str]:
    if scores.device.type != "cuda" and not INTERPRETING:
        return f"scores on {scores.device.type} (needs a CUDA tensor, or TRITON_INTERPRET=1)"
    if scores.dtype == torch.float64:
        return "float64 scores (the kernels compute in float32)"
    r, n, m = scores.shape
    if m + 1 > MAX_COLUMNS:
        return f"m + 1 = {m + 1} columns > {MAX_COLUMNS}"
    if (n - 1) * scores.stride(1) + (m - 1) * scores.stride(2) >= 2**31:
        return "scores strides too large for 32-bit offsets within a problem"
    return None


def unsupported_in_place(plan: torch.Tensor, phi: torch.Tensor, *, iters: int,
                         best: Optional[torch.Tensor] = None) -> Optional[str]:
    if plan.dtype != torch.float32:
        return f"{plan.dtype} plan (the kernels write float32)"
    n, m = plan.shape[1] - 1, plan.shape[2] - 1
    if n * plan.stride(1) + m * plan.stride(2) >= 2**31:
        return "plan strides too large for 32-bit offsets within a problem"
    return unsupported(plan[:, :-1, :-1], phi, iters=iters)


dispatch.register("sinkhorn", "triton", sinkhorn, unsupported)
dispatch.register("sinkhorn_", "triton", sinkhorn_, unsupported_in_place)
