"""Colour images of disparity, occlusion and errors, and the demo's comparison figure."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

CV_COLORMAPS = {"turbo": cv2.COLORMAP_TURBO, "jet": cv2.COLORMAP_JET, "magma": cv2.COLORMAP_MAGMA,
                "inferno": cv2.COLORMAP_INFERNO}
COLORMAPS = (*CV_COLORMAPS, "kitti")

# KITTI devkit disp_to_color: anchor colours and the share of the range each segment spans.
_KITTI_ANCHORS = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [1, 0, 1], [0, 1, 0], [0, 1, 1], [1, 1, 0], [1, 1, 1]],
                          np.float64)
_KITTI_WEIGHTS = np.array([114, 185, 114, 174, 114, 185, 114], np.float64)

# KITTI devkit error image: r = min(|e| / 3 px, (|e| / gt) / 5 %) in log-spaced bins (r <= 1 is
# "correct" under D1), coloured by ColorBrewer RdYlBu reversed.
ERROR_BIN_EDGES = (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1, 2, 4, 8, 16)
ERROR_COLORS = np.array([[49, 54, 149], [69, 117, 180], [116, 173, 209], [171, 217, 233], [224, 243, 248],
                         [254, 224, 144], [253, 174, 97], [244, 109, 67], [215, 48, 39], [165, 0, 38]], np.uint8)


def _kitti_colors(scaled: np.ndarray) -> np.ndarray:
    bounds = np.concatenate([[0], np.cumsum(_KITTI_WEIGHTS) / _KITTI_WEIGHTS.sum()])
    segment = np.clip(np.searchsorted(bounds, scaled, side="right") - 1, 0, len(_KITTI_WEIGHTS) - 1)
    t = ((scaled - bounds[segment]) / (bounds[segment + 1] - bounds[segment]))[..., None]
    rgb = _KITTI_ANCHORS[segment] * (1 - t) + _KITTI_ANCHORS[segment + 1] * t
    return (rgb * 255 + 0.5).astype(np.uint8)


def colorize_disparity(disp: np.ndarray, max_disp: Optional[float] = None, colormap: str = "turbo") -> np.ndarray:
    """uint8 RGB [H, W, 3] with ``colormap`` (turbo, jet, magma, inferno or kitti) scaled to
    ``max_disp`` (default: the map's 99th percentile; use a fixed value, e.g. the GT maximum,
    to compare methods); non-finite or non-positive pixels are black."""
    if colormap not in COLORMAPS:
        raise ValueError(f"colormap must be one of {COLORMAPS}, got {colormap!r}")
    disp = np.asarray(disp, dtype=np.float32)
    valid = np.isfinite(disp) & (disp > 0)
    if max_disp is None:
        max_disp = float(np.percentile(disp[valid], 99)) if valid.any() else 1.0
    scaled = np.clip(np.where(valid, disp, 0) / max(max_disp, 1e-6), 0, 1)
    if colormap == "kitti":
        rgb = _kitti_colors(scaled)
    else:
        rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), CV_COLORMAPS[colormap])[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def occlusion_image(occ: np.ndarray) -> np.ndarray:
    """uint8 gray [H, W]: white = occluded (probability 1)."""
    return (np.clip(np.asarray(occ, dtype=np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)


def error_image(pred: np.ndarray, gt: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """KITTI-style error map, uint8 RGB: blue shades where the error is within the D1 tolerance
    (3 px or 5 %), yellow to dark red beyond it; black without ground truth (or prediction)."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    valid = np.isfinite(gt) & (gt > 0) & np.isfinite(pred)
    if mask is not None:
        valid &= np.asarray(mask, bool)
    err = np.abs(np.where(valid, pred, 0) - np.where(valid, gt, 0))
    ratio = np.minimum(err / 3.0, err / np.where(valid, gt, 1) / 0.05)
    rgb = ERROR_COLORS[np.searchsorted(ERROR_BIN_EDGES, ratio, side="left")]
    rgb[~valid] = 0
    return rgb


def comparison_figure(path, panels: Sequence[tuple[str, np.ndarray]], title: str = "", columns: int = 3) -> Path:
    """A matplotlib PNG of labelled RGB panels on a grid (``Agg`` backend; no display needed)."""
    try:
        import matplotlib
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError("the comparison figure needs matplotlib: pip install matplotlib") from err

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = -(-len(panels) // columns)
    h, w = panels[0][1].shape[:2]
    fig, axes = plt.subplots(rows, columns, figsize=(4.0 * columns, (4.0 * h / w + 0.4) * rows + 0.4), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (label, image) in zip(axes.flat, panels):
        ax.imshow(image)
        ax.set_title(label, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
