"""Disparity maps on disk: KITTI 16-bit PNG, PFM, TIFF, numpy; one reader that picks by
extension; MPI Sintel's RGB-encoded PNG.

In memory a disparity map is float32 [H, W] in pixels of the left view; pixels without a value
are 0 or non-finite (``aauformer.loss.valid_disparity`` is the test used everywhere).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Union

import cv2
import numpy as np

from .pfm import read_pfm, write_pfm

PathLike = Union[str, os.PathLike]
KITTI_SCALE = 256.0
DISPARITY_EXTENSIONS = (".pfm", ".png", ".tif", ".tiff", ".npy", ".npz")


def _read_raw(path: PathLike, kind: str) -> np.ndarray:
    """The image file's array as stored (OpenCV: colour as BGR)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path} is not a readable {kind}")
    return raw


def _channels(raw: np.ndarray) -> int:
    return raw.shape[2] if raw.ndim == 3 else 1


def _read_png(path: PathLike, dtype, channels: int, kind: str) -> np.ndarray:
    """The PNG's array as stored, checked to be ``channels`` of ``dtype``."""
    raw = _read_raw(path, "PNG")
    if raw.dtype != dtype or _channels(raw) != channels:
        raise ValueError(f"{path} is not {kind} ({raw.dtype}, {_channels(raw)} channel(s))")
    return raw


def read_disparity_png(path: PathLike, scale: float = KITTI_SCALE) -> np.ndarray:
    """A 16-bit PNG disparity map: d = value / ``scale`` (KITTI: 256), value 0 = no data -> 0."""
    return _read_png(path, np.uint16, 1, "a 16-bit single-channel disparity PNG").astype(np.float32) / scale


def _disparity_map(disparity) -> np.ndarray:
    """``disparity`` as a float [H, W] array ([H, W, 1] is taken as [H, W])."""
    d = np.asarray(disparity)
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"a disparity map must have shape [H, W], got {d.shape}")
    return d


def write_disparity_png(path: PathLike, disparity: np.ndarray, scale: float = KITTI_SCALE) -> Path:
    """KITTI format: round(d · ``scale``) as uint16; invalid pixels (≤ 0 or non-finite) -> 0.

    Valid disparities are kept ≥ 1/scale (so they stay valid) and clipped at 65535/scale.
    """
    path = Path(path)
    d = _disparity_map(disparity).astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    values = np.clip(np.round(np.where(valid, d, 0) * scale), 1, 65535)
    if not cv2.imwrite(str(path), np.where(valid, values, 0).astype(np.uint16)):
        raise OSError(f"could not write {path}")
    return path


def read_sintel_disparity(path: PathLike) -> np.ndarray:
    """MPI Sintel's RGB-encoded disparity PNG: d = 4·R + G / 2⁶ + B / 2¹⁴ (0 = no data)."""
    raw = _read_png(path, np.uint8, 3, "an 8-bit RGB Sintel disparity PNG")
    b, g, r = (raw[..., c].astype(np.float64) for c in range(3))
    return (4 * r + g / 2**6 + b / 2**14).astype(np.float32)


def read_disparity_tiff(path: PathLike, scale: float = KITTI_SCALE) -> np.ndarray:
    """A single-channel TIFF disparity map: floating-point values as stored (the layout STTR's
    SCARED loader reads), 16-bit integers as value / ``scale``."""
    raw = _read_raw(path, "TIFF")
    if _channels(raw) != 1 or raw.dtype not in (np.float32, np.float64, np.uint16):
        raise ValueError(f"{path} is not a single-channel float or 16-bit TIFF ({raw.dtype}, {_channels(raw)} channel(s))")
    if raw.dtype == np.uint16:
        return raw.astype(np.float32) / scale
    return raw.astype(np.float32)


def read_disparity(path: PathLike, png_scale: float = KITTI_SCALE) -> np.ndarray:
    """float32 [H, W] from ``.pfm``, 16-bit ``.png`` (value / ``png_scale``), float or 16-bit
    ``.tif``/``.tiff``, ``.npy`` or ``.npz`` (its only array, or ``disparity``/``disp``/``arr_0``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        disp = read_pfm(path)
    elif suffix == ".png":
        return read_disparity_png(path, png_scale)
    elif suffix in (".tif", ".tiff"):
        return read_disparity_tiff(path, png_scale)
    elif suffix in (".npy", ".npz"):
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist")
        disp = np.load(path, allow_pickle=False)
        if suffix == ".npz":
            named = [k for k in ("disparity", "disp", "arr_0") if k in disp.files]
            if not named and len(disp.files) != 1:
                raise ValueError(f"{path} holds arrays {disp.files}; name the disparity 'disparity'")
            disp = disp[(named or disp.files)[0]]
    else:
        raise ValueError(f"{path}: unknown disparity format {suffix!r} (expected one of {DISPARITY_EXTENSIONS})")
    disp = np.asarray(disp, np.float32)
    if disp.ndim == 3:  # some writers store three identical channels
        disp = disp[..., 0]
    if disp.ndim != 2:
        raise ValueError(f"{path} holds a {disp.shape} array, not an [H, W] disparity map")
    return disp


def write_disparity(path: PathLike, disparity: np.ndarray) -> Path:
    """Write by extension: ``.pfm``, ``.png`` (KITTI 16-bit), ``.tif``/``.tiff`` (float32) or ``.npy``."""
    path = Path(path)
    suffix = path.suffix.lower()
    disp = _disparity_map(disparity).astype(np.float32)
    if suffix == ".pfm":
        return write_pfm(path, disp)
    if suffix == ".png":
        return write_disparity_png(path, disp)
    if suffix in (".tif", ".tiff"):
        if not cv2.imwrite(str(path), np.ascontiguousarray(disp)):
            raise OSError(f"could not write {path}")
        return path
    if suffix == ".npy":
        np.save(path, disp)
        return path
    raise ValueError(f"{path}: unknown disparity format {suffix!r} (expected .pfm, .png, .tiff or .npy)")
