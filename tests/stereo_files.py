"""Writers of the public on-disk stereo formats, independent of ``aauformer.io`` (so the tests
check the readers against the formats, not against our own writers), and tiny data set trees."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aauformer.data import SyntheticConfig, synthetic_pair

TINY = SyntheticConfig(height=24, width=40, min_disparity=1.0, max_disparity=6.0, layers=1)


def pfm_bytes(array: np.ndarray, little_endian: bool = True) -> bytes:
    """A PFM file: header, then float32 rows bottom to top."""
    array = np.asarray(array, np.float32)
    magic = b"PF" if array.ndim == 3 else b"Pf"
    h, w = array.shape[:2]
    scale = b"-1.0" if little_endian else b"1.0"
    data = np.ascontiguousarray(array[::-1]).astype("<f4" if little_endian else ">f4").tobytes()
    return magic + b"\n" + f"{w} {h}".encode() + b"\n" + scale + b"\n" + data


def write_pfm(path: Path, array: np.ndarray, little_endian: bool = True) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pfm_bytes(array, little_endian))
    return path


def write_png(path: Path, image: np.ndarray) -> Path:
    """uint8 RGB/gray or uint16 gray, as PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = image[..., ::-1] if image.ndim == 3 else image
    assert cv2.imwrite(str(path), np.ascontiguousarray(data))
    return path


def kitti_png(disp: np.ndarray) -> np.ndarray:
    """KITTI encoding: uint16 round(d * 256), 0 where there is no ground truth."""
    valid = np.isfinite(disp) & (disp > 0)
    return np.where(valid, np.round(np.where(valid, disp, 0) * 256), 0).astype(np.uint16)


def sintel_png(disp: np.ndarray) -> np.ndarray:
    """Sintel's encoding as its SDK writes it: RGB bytes of d / 4, d · 2⁶ mod 256, d · 2¹⁴ mod 256."""
    d = np.asarray(disp, np.float64)
    return np.stack([d / 4, (d * 2**6) % 256, (d * 2**14) % 256], axis=-1).astype(np.uint8)


def pair(seed: int, config: SyntheticConfig = TINY) -> dict:
    return synthetic_pair(config, seed=seed)


def sparse(disp: np.ndarray, seed: int) -> np.ndarray:
    """The disparity with a random third of the pixels marked missing (0)."""
    holes = np.random.default_rng(seed).random(disp.shape) < 1 / 3
    return np.where(holes, 0, disp).astype(np.float32)
