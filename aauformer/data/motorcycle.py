"""The Middlebury 2014 "Motorcycle" pair that ships inside scikit-image (reduced 4×, 741×500):
real images with dense ground truth and a known calibration, no download needed."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..io import Calibration
from ..loss import occlusion_from_disparity
from .augment import mark_out_of_frame
from .datasets import StereoDataset

# From skimage.data.stereo_motorcycle's documentation, valid for the reduced images.
MOTORCYCLE_CALIBRATION = Calibration(fx=994.978, cx=311.193, cy=254.877, doffs=31.086, baseline=0.193001)


def _skimage():
    try:
        import skimage
        import skimage.data
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError("the motorcycle pair ships with scikit-image: pip install scikit-image") from err
    return skimage


def motorcycle_files() -> tuple[Path, Path]:
    """Paths of the left and right PNGs inside the installed scikit-image."""
    skimage = _skimage()

    folder = Path(skimage.__file__).parent / "data"
    left, right = folder / "motorcycle_left.png", folder / "motorcycle_right.png"
    if not (left.is_file() and right.is_file()):
        raise FileNotFoundError(f"scikit-image {skimage.__version__} has no motorcycle pair in {folder}")
    return left, right


def motorcycle_ground_truth() -> np.ndarray:
    """float32 [500, 741] disparity; ``inf`` where there is none (7 % of the pixels)."""
    return np.asarray(_skimage().data.stereo_motorcycle()[2], np.float32)


class MotorcycleDataset(StereoDataset):
    """One sample. The pair has no occlusion mask: ``occ`` is derived from the left disparity
    (z-buffer and left border) and is approximate."""

    def __len__(self) -> int:
        return 1

    def load(self, index: int, right_view: bool = False) -> dict:
        left, right, gt = _skimage().data.stereo_motorcycle()
        valid = np.isfinite(gt) & (gt > 0)
        disp = np.where(valid, gt, 0).astype(np.float32)
        occ = occlusion_from_disparity(torch.from_numpy(disp)).numpy()
        sample = {"left": left.astype(np.float32), "right": right.astype(np.float32), "disp": disp,
                  "valid": valid, "occ": occ, "name": "motorcycle"}
        return mark_out_of_frame(sample)
