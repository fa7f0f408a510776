"""Colour images of disparity and occlusion maps."""
from __future__ import annotations

from typing import Optional

import cv2
import numpy as np


def colorize_disparity(disp: np.ndarray, max_disp: Optional[float] = None) -> np.ndarray:
    """uint8 RGB [H, W, 3] with the turbo map scaled to ``max_disp`` (default: the map's
    99th percentile); non-finite or non-positive pixels are black."""
    disp = np.asarray(disp, dtype=np.float32)
    valid = np.isfinite(disp) & (disp > 0)
    if max_disp is None:
        max_disp = float(np.percentile(disp[valid], 99)) if valid.any() else 1.0
    scaled = np.clip(np.where(valid, disp, 0) / max(max_disp, 1e-6), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return bgr[..., ::-1].copy()


def occlusion_image(occ: np.ndarray) -> np.ndarray:
    """uint8 gray [H, W]: white = occluded (probability 1)."""
    return (np.clip(np.asarray(occ, dtype=np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)


def write_rgb(path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]) if rgb.ndim == 3 else rgb):
        raise OSError(f"could not write {path}")
