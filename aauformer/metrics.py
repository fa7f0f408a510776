"""Disparity error metrics over a validity mask."""
from __future__ import annotations

from typing import Optional

import numpy as np


def disparity_errors(pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None,
                     thresholds=(1.0, 2.0, 3.0)) -> dict:
    """EPE, bad-t (% of pixels with error > t px) and KITTI D1 (% with error > 3 px and > 5 %).

    Scored where the ground truth is finite and positive (and ``mask``, if given).
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction and ground truth shapes differ: {pred.shape} and {gt.shape}")
    valid = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        valid &= np.asarray(mask, bool)
    err = np.abs(pred - gt)[valid]
    result = {"pixels": int(valid.sum())}
    if not err.size:
        return result | {"epe": float("nan")}
    result["epe"] = float(err.mean())
    for t in thresholds:
        result[f"bad{t:g}"] = float(100.0 * (err > t).mean())
    result["d1"] = float(100.0 * ((err > 3.0) & (err > 0.05 * gt[valid])).mean())
    return result
