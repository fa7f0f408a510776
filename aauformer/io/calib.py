"""Stereo calibration, disparity -> depth, and point clouds (PLY).

Units: focal lengths, principal points and ``doffs`` in pixels; the baseline and every depth
or point coordinate this module returns in **metres**. Middlebury's ``calib.txt`` gives the
baseline in millimetres and is converted on reading. Depth is

    Z = baseline · fx / (d + doffs)

where ``doffs = cx1 − cx0`` is the principal-point offset between the two cameras (0 when
the pair was rectified with a common principal point, as in KITTI). Points are in the left
camera frame: X right, Y down, Z forward.
"""
from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np

PathLike = Union[str, os.PathLike]


@dataclass
class Calibration:
    fx: float
    baseline: float  # metres
    cx: float
    cy: float
    fy: Optional[float] = None  # defaults to fx
    doffs: float = 0.0
    ndisp: Optional[int] = None  # Middlebury: a bound on the disparity range
    vmin: Optional[float] = None
    vmax: Optional[float] = None
    width: Optional[int] = None  # Middlebury/ETH3D: the image size the calibration belongs to
    height: Optional[int] = None

    def __post_init__(self):
        if self.fy is None:
            self.fy = self.fx
        if not (self.fx > 0 and self.fy > 0 and self.baseline > 0):
            raise ValueError(f"focal length and baseline must be positive, got fx={self.fx}, "
                             f"fy={self.fy}, baseline={self.baseline} m")

    def scaled(self, factor: float) -> "Calibration":
        """The calibration of the images resized by ``factor`` (pixel quantities scale)."""
        pixel = {k: getattr(self, k) * factor for k in ("fx", "fy", "cx", "cy", "doffs")}
        ranges = {k: None if getattr(self, k) is None else getattr(self, k) * factor for k in ("vmin", "vmax")}
        ints = {k: None if getattr(self, k) is None else int(round(getattr(self, k) * factor))
                for k in ("ndisp", "width", "height")}
        return dataclasses.replace(self, **pixel, **ranges, **ints)

    def check_image_size(self, height: int, width: int, source: object) -> None:
        """A calibration made for another resolution gives wrong depth silently: refuse it."""
        if self.width not in (None, width) or self.height not in (None, height):
            raise ValueError(f"calibration {source} is for {self.width}x{self.height} images, the image is "
                             f"{width}x{height} (a calib.txt of another resolution of the dataset?)")


def _matrix(text: str, key: str, path: Path) -> np.ndarray:
    numbers = [float(v) for v in re.split(r"[\s;\[\]]+", text) if v]
    if len(numbers) != 9:
        raise ValueError(f"{path}: {key} must be a 3x3 matrix, got {text!r}")
    return np.array(numbers).reshape(3, 3)


def read_middlebury_calib(path: PathLike) -> Calibration:
    """Middlebury 2014 / MiddEval3 / ETH3D ``calib.txt`` (``key=value`` lines; ``cam0``,
    ``cam1`` as ``[f 0 cx; 0 f cy; 0 0 1]``, ``doffs``, ``baseline`` in mm, optional ``ndisp``,
    ``vmin``, ``vmax``). ``doffs`` is derived from ``cam1 − cam0`` when absent (ETH3D)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    values = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            key, value = line.split("=", 1)
            values[key.strip()] = value.strip()
    missing = [k for k in ("cam0", "baseline") if k not in values]
    if missing:
        raise ValueError(f"{path} is not a Middlebury calib.txt: no {', '.join(missing)}")
    cam0 = _matrix(values["cam0"], "cam0", path)
    doffs = float(values["doffs"]) if "doffs" in values else (
        _matrix(values["cam1"], "cam1", path)[0, 2] - cam0[0, 2] if "cam1" in values else 0.0)

    def optional(key, kind):
        return kind(float(values[key])) if key in values else None

    return Calibration(fx=cam0[0, 0], fy=cam0[1, 1], cx=cam0[0, 2], cy=cam0[1, 2], doffs=doffs,
                       baseline=float(values["baseline"]) / 1000.0, ndisp=optional("ndisp", int),
                       vmin=optional("vmin", float), vmax=optional("vmax", float),
                       width=optional("width", int), height=optional("height", int))


def read_intrinsics_file(path: PathLike) -> Calibration:
    """A ``K.txt`` (FoundationStereo style): the 9 entries of K on line 1, the baseline in
    metres on line 2."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    try:
        k = np.array([float(v) for v in lines[0].split()]).reshape(3, 3)
        baseline = float(lines[1].split()[0])
    except (IndexError, ValueError) as err:
        raise ValueError(f"{path} is not a K.txt file (line 1: 9 numbers of K; line 2: baseline in m)") from err
    return Calibration(fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2], baseline=baseline)


def read_calibration(path: PathLike) -> Calibration:
    """Middlebury/ETH3D ``calib.txt`` (``key=value``) or a ``K.txt``, told apart by content."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    text = path.read_text(errors="replace")
    return read_middlebury_calib(path) if "=" in text else read_intrinsics_file(path)


def disparity_to_depth(disparity: np.ndarray, calib: Calibration) -> np.ndarray:
    """Depth in metres, float32; NaN where the disparity is missing (non-finite or ≤ 0) or
    ``d + doffs ≤ 0``."""
    d = np.asarray(disparity, np.float64)
    valid = np.isfinite(d) & (d > 0) & (d + calib.doffs > 0)
    depth = calib.baseline * calib.fx / np.where(valid, d + calib.doffs, 1.0)
    return np.where(valid, depth, np.nan).astype(np.float32)


def depth_to_points(depth: np.ndarray, calib: Calibration, mask: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
    """(points [P, 3] float32 in metres, pixel indices [P, 2] as (row, col)) of finite depths
    (and ``mask``)."""
    depth = np.asarray(depth, np.float64)
    keep = np.isfinite(depth)
    if mask is not None:
        keep &= np.asarray(mask, bool)
    rows, cols = np.nonzero(keep)
    z = depth[rows, cols]
    points = np.stack([(cols - calib.cx) * z / calib.fx, (rows - calib.cy) * z / calib.fy, z], axis=1)
    return points.astype(np.float32), np.stack([rows, cols], axis=1)


def write_ply(path: PathLike, points: np.ndarray, colors: Optional[np.ndarray] = None) -> Path:
    """Binary little-endian PLY of float32 x, y, z (and uint8 red, green, blue)."""
    path = Path(path)
    points = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.dtype != np.uint8:
            raise TypeError(f"colors must be uint8 RGB (0..255), got {colors.dtype}")
        colors = colors.reshape(-1, 3)
        if len(colors) != len(points):
            raise ValueError(f"{len(points)} points but {len(colors)} colours")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(points), dtype=fields)
    vertices["x"], vertices["y"], vertices["z"] = points.T
    if colors is not None:
        vertices["red"], vertices["green"], vertices["blue"] = colors.T
    kinds = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property {kinds[t]} {name}" for name, t in fields] + ["end_header"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertices.tobytes())
    return path


def read_ply(path: PathLike) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Points (and colours) of a PLY written by :func:`write_ply`."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file")
        header = [b"ply"]
        while header[-1] != b"end_header":
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: the PLY header ends before end_header (truncated?)")
            header.append(line.strip())
        try:
            header = [line.decode("ascii") for line in header]
            count = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
        except (UnicodeDecodeError, StopIteration, IndexError, ValueError) as err:
            raise ValueError(f"{path} has no readable vertex count in its PLY header") from err
        names = [line.split()[2] for line in header if line.startswith("property")]
        dtype = np.dtype([(n, "<f4") if n in ("x", "y", "z") else (n, "u1") for n in names])
        data = f.read(count * dtype.itemsize)
        if len(data) != count * dtype.itemsize:
            raise ValueError(f"{path} holds {len(data)} bytes of vertices, its header {count} vertices of "
                             f"{dtype.itemsize} bytes (truncated?)")
        vertices = np.frombuffer(data, dtype=dtype)
    points = np.stack([vertices[c] for c in "xyz"], axis=1)
    colors = np.stack([vertices[c] for c in ("red", "green", "blue")], axis=1) if "red" in names else None
    return points, colors
