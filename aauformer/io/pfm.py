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


def _header_tokens(f, path: Path) -> list[str]:
    """The four header fields (magic, width, height, scale). Writers differ in where they break
    lines (three lines, or ``W H scale`` on one), so fields are read as whitespace-separated
    tokens; the single whitespace byte after the scale ends the header."""
    tokens, current = [], b""
    while len(tokens) < 4:
        byte = f.read(1)
        if not byte:
            raise ValueError(f"{path} is not a PFM file: the header ends after {len(tokens)} of 4 fields")
        if byte.isspace():
            if current:
                tokens.append(current)
                current = b""
        elif len(current) > 32 or byte[0] > 127:
            raise ValueError(f"{path} is not a PFM file: unreadable header")
        else:
            current += byte
    return [t.decode("ascii") for t in tokens]


def read_pfm(path: PathLike) -> np.ndarray:
    """float32 [H, W] (``Pf``) or [H, W, 3] (``PF``), top row first, native byte order."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    with open(path, "rb") as f:
        magic, *fields = _header_tokens(f, path)
        if magic not in ("Pf", "PF"):
            raise ValueError(f"{path} is not a PFM file: header starts with {magic[:8]!r}, not 'Pf' or 'PF'")
        try:
            width, height = int(fields[0]), int(fields[1])
            scale = float(fields[2])
        except ValueError as err:
            raise ValueError(f"{path} has a malformed PFM header {fields!r}") from err
        if width <= 0 or height <= 0 or scale == 0 or not np.isfinite(scale):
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
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
            or array.dtype == np.bool_):
        raise ValueError(f"PFM holds real numbers, got dtype {array.dtype}")
    magic = "PF" if array.ndim == 3 else "Pf"
    height, width = array.shape[:2]
    dtype = np.dtype("<f4" if little_endian else ">f4")
    header = f"{magic}\n{width} {height}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    with open(path, "wb") as f:
        f.write(header)
        f.write(np.ascontiguousarray(np.flipud(array), dtype=dtype).tobytes())
    return path
