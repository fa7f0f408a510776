"""Training loss (paper appendix A, SPEC §2) and occlusion ground truth from disparities."""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from .head import sparse_plan_gradient_ok

PROB_EPS = 1e-6


def valid_disparity(disp: torch.Tensor) -> torch.Tensor:
    """Ground truth is valid where finite and positive (0 and inf mark "no data" in the formats)."""
    return torch.isfinite(disp) & (disp > 0)


def occlusion_from_disparity(
    disp_left: torch.Tensor, disp_right: Optional[torch.Tensor] = None, threshold: float = 1.0
) -> torch.Tensor:
    """Left-view occlusion mask [..., H, W] (bool) from ground-truth disparity.

    A valid left pixel x with disparity d is occluded if x − d falls outside the right image,
    or if its match is inconsistent: with ``disp_right``, |d_R(round(x − d)) − d| > threshold
    (where d_R is valid); without it, another left pixel of larger disparity (by more than
    ``threshold``) lands on the same right column (z-buffer). Invalid pixels are not marked.
    """
    valid = valid_disparity(disp_left)
    d = torch.where(valid, disp_left, torch.zeros_like(disp_left))
    w = d.shape[-1]
    x = torch.arange(w, device=d.device, dtype=d.dtype)
    target = x - d
    out_of_frame = valid & (target < 0)
    column = target.round().clamp(0, w - 1).long()
    in_frame = valid & ~out_of_frame
    if disp_right is not None:
        if disp_right.shape != disp_left.shape:
            raise ValueError(
                f"disp_right must match disp_left, got {tuple(disp_right.shape)} and {tuple(disp_left.shape)}"
            )
        d_r = disp_right.gather(-1, column)
        inconsistent = valid_disparity(d_r) & ((d_r - d).abs() > threshold)
    else:
        nearest = torch.zeros_like(d).scatter_reduce(
            -1, column, torch.where(in_frame, d, torch.zeros_like(d)), reduce="amax", include_self=True
        )
        inconsistent = nearest.gather(-1, column) > d + threshold
    return out_of_frame | (in_frame & inconsistent)


@dataclass
class LossWeights:
    rr: float = 1.0
    l1_raw: float = 1.0
    l1: float = 1.0
    occ_bce: float = 1.0


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over ``mask`` (0, with zero gradients, for an empty mask), without
    reading the mask on the host: boolean indexing would wait for the GPU on every term."""
    return torch.where(mask, values, 0.0).sum() / mask.sum().clamp(min=1)


class _SparseGradGather(torch.autograd.Function):
    """``torch.gather(x, dim, index)`` whose gradient is a sparse COO tensor (one entry per
    gathered element) in a plain backward, and dense, differentiable, under create_graph."""

    @staticmethod
    def forward(ctx, x, dim, index):
        ctx.save_for_backward(index)
        ctx.dim, ctx.shape = dim, x.shape
        return x.gather(dim, index)

    @staticmethod
    def backward(ctx, grad):
        (index,) = ctx.saved_tensors
        if torch.is_grad_enabled():
            return grad.new_zeros(ctx.shape).scatter_add(ctx.dim, index, grad), None, None
        dim = ctx.dim % index.dim()
        coords = [index if k == dim else
                  torch.arange(size, device=index.device).view([-1 if i == k else 1 for i in range(index.dim())])
                  .expand_as(index) for k, size in enumerate(index.shape)]
        indices = torch.stack(coords).flatten(1)
        return _sparse_coo(indices, grad.reshape(-1), ctx.shape), None, None


# torch 2.11 (CUDA) warns that the invariant checks are "implicitly disabled" even with
# check_invariants=False passed: a training step printed it, with its talk of memory errors.
# The indices here are valid by construction.
SPARSE_CHECKS_WARNING = "Sparse invariant checks are implicitly disabled"


def _sparse_coo(indices: torch.Tensor, values: torch.Tensor, shape) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=SPARSE_CHECKS_WARNING)
        return torch.sparse_coo_tensor(indices, values, shape, check_invariants=False)


class AAUformerLoss(nn.Module):
    """w1·L_rr + w2·SmoothL1(disp_low) + w3·SmoothL1(disp) + w4·BCE(occ).

    ``L_rr`` is the paper's two-part mean: −log of T linearly interpolated at the sub-pixel
    target column x − d/s over matched low-res pixels, plus −log T[x, dustbin] over occluded
    ones. Low-res ground truth is the full-resolution pixel (s·y + ⌊s/2⌋, s·x + ⌊s/2⌋).
    Disparity terms use valid, non-occluded pixels; the BCE uses occluded and matched pixels.
    """

    def __init__(self, weights: Optional[LossWeights] = None):
        super().__init__()
        self.weights = weights or LossWeights()

    def forward(self, outputs: dict, disp: torch.Tensor, occ: Optional[torch.Tensor] = None,
                valid: Optional[torch.Tensor] = None) -> dict:
        """outputs: the model's dict; disp [N, H, W] ground truth (invalid: ≤ 0 or non-finite);
        occ [N, H, W] occlusion (derived from ``disp`` when None); valid: extra mask."""
        for name, mask in (("disp", disp), ("occ", occ), ("valid", valid)):
            if mask is not None and mask.shape != outputs["disp"].shape:
                raise ValueError(f"{name} must have shape {tuple(outputs['disp'].shape)}, got {tuple(mask.shape)}")
        if occ is not None and occ.is_floating_point():
            raise TypeError("occ must be a boolean (or integer 0/1) mask, got floating values: threshold "
                            "occlusion probabilities first")
        disp = disp.float()
        is_valid = valid_disparity(disp) if valid is None else valid_disparity(disp) & valid.bool()
        occ = occlusion_from_disparity(disp) if occ is None else occ.bool()
        matched = is_valid & ~occ

        s = outputs["stride"]
        log_plan = outputs["log_plan"]
        n, h, w = outputs["disp_low"].shape
        big_h, big_w = disp.shape[-2:]
        ys = torch.arange(h, device=disp.device) * s + s // 2
        xs = torch.arange(w, device=disp.device) * s + s // 2
        inside = (ys < big_h)[:, None] & (xs < big_w)[None, :]
        rows, cols = ys.clamp(max=big_h - 1), xs.clamp(max=big_w - 1)

        def low(t):
            return t[:, rows][:, :, cols]

        disp_low = torch.where(low(matched), low(disp), 0.0)  # a Python 0: no host-to-device copy
        target = torch.arange(w, device=disp.device) - disp_low / s
        matched_low = low(matched) & inside & (target >= 0)
        occ_low = low(occ) & inside

        left_tap = target.floor().clamp(0, w - 1)
        frac = (target - left_tap).clamp(0, 1)
        right_tap = (left_tap + 1).clamp(max=w - 1)
        # One gather of the three plan entries a low-res pixel reads (the target's two taps, its
        # dustbin column), rows < w of the plan. Its backward runs first and a dense gradient
        # would stay allocated, plan-sized, through the head's whole backward (the training
        # step's memory peak) until the head's gradient joins it; where the head allows it the
        # gradient is sparse instead, three entries a pixel.
        columns = torch.stack([left_tap, right_tap, torch.full_like(left_tap, w)], dim=-1).long()
        taps = (_SparseGradGather.apply if sparse_plan_gradient_ok(log_plan) else torch.gather)(log_plan, -1, columns)
        taps = taps.float()
        log_t = torch.logaddexp(taps[..., 0] + torch.log1p(-frac), taps[..., 1] + torch.log(frac))
        rr = _masked_mean(-log_t, matched_low) + _masked_mean(-taps[..., 2], occ_low)

        l1_raw = _masked_mean(F.smooth_l1_loss(outputs["disp_low"].float(), disp_low, reduction="none"), matched_low)
        gt = torch.where(matched, disp, 0.0)
        l1 = _masked_mean(F.smooth_l1_loss(outputs["disp"].float(), gt, reduction="none"), matched)
        prob = outputs["occ"].float().clamp(PROB_EPS, 1 - PROB_EPS)
        bce = _masked_mean(F.binary_cross_entropy(prob, occ.float(), reduction="none"), occ | matched)

        wt = self.weights
        total = wt.rr * rr + wt.l1_raw * l1_raw + wt.l1 * l1 + wt.occ_bce * bce
        return {"total": total, "rr": rr, "l1_raw": l1_raw, "l1": l1, "occ_bce": bce}
