"""PFM (portable float map): the disparity format of SceneFlow, Middlebury and ETH3D.

Layout: a text header of three lines — ``Pf`` (one channel) or ``PF`` (three), ``W H``, and a
scale whose sign gives the byte order (negative: little-endian) — then float32 rows stored
**bottom to top**. ``inf`` marks pixels without ground truth in Middlebury and ETH3D files.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Union

import numpy as np

PathLike = Union[str, os.PathLike]


def _header_line(f, path: Path, what: str) -> str:
    line = f.readline()
    if not line:
        raise ValueError(f"{path} is not a PFM file: missing {what}")
    try:
        return line.decode("ascii").strip()
    except UnicodeDecodeError as err:
        raise ValueError(f"{path} is not a PFM file: unreadable {what}") from err


def read_pfm(path: PathLike) -> np.ndarray:
    """float32 [H, W] (``Pf``) or [H, W, 3] (``PF``), top row first, native byte order."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    with open(path, "rb") as f:
        magic = _header_line(f, path, "the Pf/PF magic")
        if magic not in ("Pf", "PF"):
            raise ValueError(f"{path} is not a PFM file: header starts with {magic[:8]!r}, not 'Pf' or 'PF'")
        dims = _header_line(f, path, "the width and height").split()
        scale = _header_line(f, path, "the scale")
        try:
            width, height = (int(v) for v in dims)
            scale = float(scale)
        except ValueError as err:
            raise ValueError(f"{path} has a malformed PFM header ({dims!r}, {scale!r})") from err
        if width <= 0 or height <= 0 or scale == 0:
            raise ValueError(f"{path} has a malformed PFM header: {width}x{height}, scale {scale}")
        channels = 3 if magic == "PF" else 1
        dtype = np.dtype("<f4" if scale < 0 else ">f4")
        count = width * height * channels
        raw = f.read(count * 4)
    if len(raw) != count * 4:
        raise ValueError(f"{path} is truncated: {len(raw)} of {count * 4} data bytes")
    data = np.frombuffer(raw, dtype=dtype)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path: PathLike, array: np.ndarray, little_endian: bool = True) -> Path:
    """Write float [H, W] or [H, W, 3] as PFM (rows bottom to top; ``inf``/``nan`` kept)."""
    path = Path(path)
    array = np.asarray(array)
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise ValueError(f"PFM holds [H, W] or [H, W, 3] arrays, got shape {array.shape}")
    magic = "PF" if array.ndim == 3 else "Pf"
    height, width = array.shape[:2]
    dtype = np.dtype("<f4" if little_endian else ">f4")
    header = f"{magic}\n{width} {height}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    with open(path, "wb") as f:
        f.write(header)
        f.write(np.ascontiguousarray(np.flipud(array), dtype=dtype).tobytes())
    return path
