"""Epipolar row attention with data and position terms, and its matching scores (SPEC §1.2)."""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference

MASKS = (None, "lower", "upper")
dispatch.register("row_attention", "torch", reference.row_attention)
dispatch.register("row_logits", "torch", reference.row_logits)
dispatch.register("row_logits_out", "torch", reference.copying_out(reference.row_logits))
dispatch.load_backends(__name__)


def _validate(q, k, v, pq, pk, scale, kv_len, mask):
    checks.tensor("q", q, 4, "[R, heads, Wq, d]")
    checks.tensor("k", k, 4, "[R, heads, Wk, d]")
    named = {"q": q, "k": k}
    if v is not None:
        checks.tensor("v", v, 4, "[R, heads, Wk, d]")
        checks.same_shape("k", k, "v", v)
        named["v"] = v
    checks.same_device_dtype(named)
    r, heads, wq, d = q.shape
    if k.shape[0] != r or k.shape[1] != heads or k.shape[3] != d:
        raise ValueError(
            f"q [R, heads, Wq, d] and k [R, heads, Wk, d] must agree in R, heads and d, "
            f"got {tuple(q.shape)} and {tuple(k.shape)}"
        )
    wk = k.shape[2]
    for name, t in (("pq", pq), ("pk", pk)):
        checks.tensor(name, t, 3, "[heads, 2P-1, d]")
        if t.device != q.device:
            raise ValueError(f"{name} is on {t.device} but q is on {q.device}")
        if t.shape[0] != heads or t.shape[2] != d or t.shape[1] % 2 == 0 or (t.shape[1] + 1) // 2 < max(wq, wk):
            raise ValueError(
                f"{name} must have shape [heads, 2P-1, d] with heads={heads}, d={d} and P >= max(Wq, Wk) = "
                f"{max(wq, wk)}, got {tuple(t.shape)}"
            )
    checks.same_shape("pq", pq, "pk", pk)
    if kv_len is not None:
        kv_len = checks.positive_int("kv_len", kv_len)
        if kv_len > wk:
            raise ValueError(f"kv_len must be <= Wk = {wk}, got {kv_len}")
        if kv_len == wk:
            kv_len = None
    if mask not in MASKS:
        raise ValueError(f"mask must be one of {MASKS}, got {mask!r}")
    return checks.scale(scale, d), kv_len


def row_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    pq: torch.Tensor,
    pk: torch.Tensor,
    *,
    scale: Optional[float] = None,
    kv_len: Optional[int] = None,
    mask: Optional[str] = None,
    backend: Optional[str] = None,
) -> torch.Tensor:
    """softmax_j(scale·(q_i·k_j + q_i·pk[j−i] + pq[i−j]·k_j)) · v per row and head.

    q ``[R, heads, Wq, d]``, k and v ``[R, heads, Wk, d]``, tables ``[heads, 2P−1, d]``
    (row t is offset t − (P−1), P ≥ max(Wq, Wk)). Keys ``j >= kv_len`` are excluded;
    ``mask="lower"`` keeps j ≤ i, ``"upper"`` keeps j ≥ i. A query left with no key outputs 0.
    """
    scale, kv_len = _validate(q, k, v, pq, pk, scale, kv_len, mask)
    args, kwargs = (q, k, v, pq, pk), dict(scale=scale, kv_len=kv_len, mask=mask)
    return dispatch.resolve("row_attention", backend, q.device, args, kwargs)(*args, **kwargs)


def row_logits(
    q: torch.Tensor,
    k: torch.Tensor,
    pq: torch.Tensor,
    pk: torch.Tensor,
    *,
    scale: Optional[float] = None,
    kv_len: Optional[int] = None,
    mask: Optional[str] = None,
    out: Optional[torch.Tensor] = None,
    backend: Optional[str] = None,
) -> torch.Tensor:
    """The three logit terms of :func:`row_attention` summed over heads, excluded keys as −inf.

    Returns float32 ``[R, Wq, Wk]`` (float64 for float64 inputs): the matching scores. With
    ``out`` (that shape and dtype, any strides, e.g. ``plan[:, :n, :m]`` of the buffer that
    :func:`~aau_kernels.sinkhorn_` then transforms in place), they are written there and ``out``
    is returned; no gradient is recorded then.
    """
    scale, kv_len = _validate(q, k, None, pq, pk, scale, kv_len, mask)
    kwargs = dict(scale=scale, kv_len=kv_len, mask=mask)
    if out is None:
        return dispatch.resolve("row_logits", backend, q.device, (q, k, pq, pk), kwargs)(q, k, pq, pk, **kwargs)
    _validate_out(out, q, k, pq, pk)
    args = (q, k, pq, pk, out)
    return dispatch.resolve("row_logits_out", backend, q.device, args, kwargs)(*args, **kwargs)


def _validate_out(out, q, k, pq, pk) -> None:
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"out must be a torch.Tensor, got {type(out).__name__}")
    shape = (q.shape[0], q.shape[2], k.shape[2])
    if tuple(out.shape) != shape:
        raise ValueError(f"out must have shape [R, Wq, Wk] = {list(shape)}, got {tuple(out.shape)}")
    dtype = checks.compute_dtype(q.dtype)
    if out.dtype != dtype:
        raise TypeError(f"out must have dtype {dtype} (row_logits' result for {q.dtype} inputs), got {out.dtype}")
    if out.device != q.device:
        raise ValueError(f"out is on {out.device} but q is on {q.device}")
    checks.writable("out", out, {"q": q, "k": k, "pq": pq, "pk": pk})
    if torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, pq, pk, out)):
        raise RuntimeError("row_logits with out= records no gradient: call it under torch.no_grad(), or without out")
