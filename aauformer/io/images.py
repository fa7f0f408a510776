"""Reading stereo images with one clear error per problem; writing 8-bit images."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Union

import cv2
import numpy as np

PathLike = Union[str, os.PathLike]
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")


def read_image(path: PathLike, what: str = "image") -> np.ndarray:
    """uint8 RGB [H, W, 3]. Gray images are repeated to three channels, alpha is dropped and
    16-bit images are reduced to 8 bits. ``what`` names the image in error messages."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    if not path.is_file():
        raise ValueError(f"{what} {path} is not a file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{what} {path} is not a readable image")
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ValueError(f"{what} {path} has {image.dtype} pixels; expected 8- or 16-bit")
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    if image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    raise ValueError(f"{what} {path} has {image.shape[2]} channels; expected 1, 3 or 4")


def read_stereo_pair(left: PathLike, right: PathLike, min_size: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Both images of a rectified pair as uint8 RGB; they must have the same size."""
    left_image, right_image = read_image(left, "left image"), read_image(right, "right image")
    if left_image.shape != right_image.shape:
        (lh, lw), (rh, rw) = left_image.shape[:2], right_image.shape[:2]
        raise ValueError(f"left image {left} is {lw}x{lh} but right image {right} is {rw}x{rh}")
    if min(left_image.shape[:2]) < min_size:
        h, w = left_image.shape[:2]
        raise ValueError(f"images {left} and {right} are {w}x{h}; both sides must be at least {min_size}")
    return left_image, right_image


def write_image(path: PathLike, image: np.ndarray) -> Path:
    """Write uint8/uint16 gray [H, W], RGB [H, W, 3] or RGBA [H, W, 4] (lossless for PNG)."""
    path = Path(path)
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"write_image takes uint8 or uint16 pixels, got {image.dtype} (scale and cast floats first)")
    if not (image.ndim == 2 or image.ndim == 3 and image.shape[-1] in (1, 3, 4)):
        raise ValueError(f"write_image takes [H, W], [H, W, 3] or [H, W, 4] images, got shape {image.shape}")
    order = {3: [2, 1, 0], 4: [2, 1, 0, 3]}.get(image.shape[-1] if image.ndim == 3 else 1)  # OpenCV is BGR(A)
    data = np.ascontiguousarray(image[..., order]) if order else image
    if not cv2.imwrite(str(path), data):
        raise OSError(f"could not write {path}")
    return path
