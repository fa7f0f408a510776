"""Disparity and occlusion metrics over stated masks, per image and pooled over a data set.

Scored pixels: ground truth finite and positive, inside ``mask``, and (for sparse methods)
a finite prediction; ``density`` says which share of the GT pixels had a prediction.
EPE = mean |pred − gt|; bad-t = % with error > t px; KITTI D1 = % with error > 3 px **and**
> 5 % of the ground truth; occlusion IoU = |P ∩ G| / |P ∪ G| with P = (occ prob > 0.5).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

THRESHOLDS = (1.0, 2.0, 3.0)


def disparity_errors(pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None,
                     thresholds=THRESHOLDS) -> dict:
    """``pixels``, ``density`` (%), ``epe``, ``bad{t}`` (%) and ``d1`` (%) of one image."""
    return _summary(_counts(pred, gt, mask, thresholds), thresholds)


def occlusion_iou(occ_prob: np.ndarray, occ_gt: np.ndarray, mask: Optional[np.ndarray] = None,
                  threshold: float = 0.5) -> float:
    """IoU of the predicted occlusion (probability > ``threshold``) with the ground truth over
    ``mask`` (NaN if both are empty)."""
    inter, union = _iou_counts(occ_prob, occ_gt, mask, threshold)
    return inter / union if union else float("nan")


def _counts(pred, gt, mask, thresholds) -> dict:
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction and ground truth shapes differ: {pred.shape} and {gt.shape}")
    has_gt = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        has_gt &= np.asarray(mask, bool)
    scored = has_gt & np.isfinite(pred)
    err = np.abs(pred[scored] - gt[scored])
    return {
        "gt_pixels": int(has_gt.sum()),
        "pixels": int(scored.sum()),
        "abs_error": float(err.sum()),
        **{f"bad{t:g}": int((err > t).sum()) for t in thresholds},
        "d1": int(((err > 3.0) & (err > 0.05 * gt[scored])).sum()),
    }


def _summary(counts: dict, thresholds) -> dict:
    n = counts["pixels"]
    result = {"pixels": n, "density": 100.0 * n / counts["gt_pixels"] if counts["gt_pixels"] else float("nan")}
    if not n:
        return result | {"epe": float("nan"), **{f"bad{t:g}": float("nan") for t in thresholds}, "d1": float("nan")}
    result["epe"] = counts["abs_error"] / n
    for t in thresholds:
        result[f"bad{t:g}"] = 100.0 * counts[f"bad{t:g}"] / n
    result["d1"] = 100.0 * counts["d1"] / n
    return result


def _iou_counts(occ_prob, occ_gt, mask, threshold) -> tuple[int, int]:
    pred = np.asarray(occ_prob) > threshold
    gt = np.asarray(occ_gt, bool)
    if mask is not None:
        mask = np.asarray(mask, bool)
        pred, gt = pred & mask, gt & mask
    return int((pred & gt).sum()), int((pred | gt).sum())


class MetricAccumulator:
    """Collects per-image metrics for named masks; :meth:`summary` gives, per mask, the mean
    over images (each image weighs the same) and the pooled value over all scored pixels."""

    def __init__(self, thresholds=THRESHOLDS):
        self.thresholds = thresholds
        self.images: list[dict] = []
        self._pooled: dict[str, dict] = {}
        self._occ = [0, 0]

    def add(self, name: str, pred: np.ndarray, gt: np.ndarray, masks: dict,
            occ_prob: Optional[np.ndarray] = None, occ_gt: Optional[np.ndarray] = None,
            occ_mask: Optional[np.ndarray] = None) -> dict:
        """Score one image on each of ``masks`` (name -> bool mask or None); with ``occ_gt``
        also the occlusion IoU over ``occ_mask``. Returns the image's record."""
        record = {"name": name}
        for mask_name, mask in masks.items():
            counts = _counts(pred, gt, mask, self.thresholds)
            pooled = self._pooled.setdefault(mask_name, dict.fromkeys(counts, 0))
            for key, value in counts.items():
                pooled[key] += value
            record[mask_name] = _summary(counts, self.thresholds)
        if occ_gt is not None and occ_prob is not None:
            inter, union = _iou_counts(occ_prob, occ_gt, occ_mask, 0.5)
            self._occ[0] += inter
            self._occ[1] += union
            record["occ_iou"] = inter / union if union else float("nan")
        self.images.append(record)
        return record

    def summary(self) -> dict:
        """``{mask: {"mean": {...}, "pooled": {...}}, "occ_iou": {...}}``; image means skip
        images without scored pixels."""
        means = image_means(self.images, self.thresholds)
        result = {mask_name: {"mean": means[mask_name], "pooled": _summary(pooled, self.thresholds)}
                  for mask_name, pooled in self._pooled.items()}
        if "occ_iou" in means:
            result["occ_iou"] = {"mean": means["occ_iou"],
                                 "pooled": self._occ[0] / self._occ[1] if self._occ[1] else float("nan")}
        return result


def image_means(images: list[dict], thresholds=THRESHOLDS) -> dict:
    """From per-image records (:meth:`MetricAccumulator.add`, e.g. gathered from several
    processes): per mask the mean over the images with scored pixels, with their count, and
    the mean occlusion IoU where the records have one."""
    result = {}
    keys = ("epe", *(f"bad{t:g}" for t in thresholds), "d1", "density")
    for mask_name in (k for k in (images[0] if images else {}) if k not in ("name", "occ_iou")):
        records = [r[mask_name] for r in images if r[mask_name]["pixels"]]
        mean = {k: float(np.mean([r[k] for r in records])) if records else float("nan") for k in keys}
        result[mask_name] = mean | {"images": len(records)}
    if any("occ_iou" in r for r in images):
        ious = [r["occ_iou"] for r in images if "occ_iou" in r and np.isfinite(r["occ_iou"])]
        result["occ_iou"] = float(np.mean(ious)) if ious else float("nan")
    return result
