"""OpenCV semi-global block matching (StereoSGBM): the classic baseline next to AAUformer.

The parameters follow OpenCV's guidance: P1 = 8·cn·bs², P2 = 32·cn·bs² (cn = 3 channels),
``disp12MaxDiff`` 1, ``preFilterCap`` 63, ``uniquenessRatio`` 10, speckle filter window 100 and
range 2, ``MODE_SGBM_3WAY``. SGBM is sparse: pixels it rejects (uniqueness, left-right check,
speckles, the leftmost ``min_disparity + num_disparities`` columns) have no value. Score it
either on its own pixels (with the density) or after :func:`fill_row_holes`, and say which.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

MODES = {"3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH}


@dataclass
class SGBMParams:
    num_disparities: int = 64  # a multiple of 16; must exceed the largest disparity
    min_disparity: int = 0
    block_size: int = 3
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    mode: str = "3way"

    def __post_init__(self):
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be a positive odd number, got {self.block_size}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {tuple(MODES)}, got {self.mode!r}")

    @property
    def p1(self) -> int:
        return 8 * 3 * self.block_size**2

    @property
    def p2(self) -> int:
        return 32 * 3 * self.block_size**2

    def describe(self) -> dict:
        return {**asdict(self), "P1": self.p1, "P2": self.p2}


def sgbm_disparity(left: np.ndarray, right: np.ndarray, params: SGBMParams | None = None) -> np.ndarray:
    """float32 [H, W] left-view disparity from uint8 RGB images; NaN where SGBM gives none."""
    p = params or SGBMParams()
    width = left.shape[1]
    if width <= p.min_disparity + p.num_disparities:  # OpenCV fails with a bogus allocation error
        raise ValueError(f"SGBM needs images wider than min_disparity + num_disparities = "
                         f"{p.min_disparity + p.num_disparities} px, got {width} px; lower the disparities")
    matcher = cv2.StereoSGBM_create(
        minDisparity=p.min_disparity, numDisparities=p.num_disparities, blockSize=p.block_size, P1=p.p1, P2=p.p2,
        disp12MaxDiff=p.disp12_max_diff, preFilterCap=p.pre_filter_cap, uniquenessRatio=p.uniqueness_ratio,
        speckleWindowSize=p.speckle_window_size, speckleRange=p.speckle_range, mode=MODES[p.mode])
    raw = matcher.compute(np.ascontiguousarray(left[..., ::-1]), np.ascontiguousarray(right[..., ::-1]))
    disp = raw.astype(np.float32) / 16.0  # fixed point with 4 fractional bits
    disp[raw < p.min_disparity * 16] = np.nan  # invalid pixels come out as (min_disparity - 1) * 16
    return disp


def fill_row_holes(disp: np.ndarray) -> np.ndarray:
    """Dense map: every missing (non-finite) pixel takes the last valid value to its left in the
    same row; missing pixels before a row's first valid one take that first value (rows with no
    valid pixel become 0). The hole filling of the Middlebury SDK and KITTI devkit, simplified."""
    disp = np.asarray(disp, np.float32)
    valid = np.isfinite(disp)
    cols = np.where(valid, np.arange(disp.shape[1])[None, :], -1)
    last = np.maximum.accumulate(cols, axis=1)  # index of the last valid pixel at or left of x
    first = np.where(valid.any(axis=1), valid.argmax(axis=1), 0)
    source = np.where(last >= 0, last, first[:, None])
    filled = np.take_along_axis(disp, source, axis=1)
    return np.where(np.isfinite(filled), filled, 0).astype(np.float32)
