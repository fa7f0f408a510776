"""Conversion of user images (numpy, PIL, tensors in [0, 255]) to normalised model input."""
from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize(images: torch.Tensor) -> torch.Tensor:
    """[N, 3, H, W] in [0, 255] -> ImageNet-normalised float32."""
    mean = torch.tensor(IMAGENET_MEAN, device=images.device).view(1, 3, 1, 1) * 255
    std = torch.tensor(IMAGENET_STD, device=images.device).view(1, 3, 1, 1) * 255
    return (images.float() - mean) / std


# PIL modes read as they are: gray, RGB(A) and single-channel integer or float pixels.
PIL_MODES_AS_IS = ("L", "RGB", "RGBA", "I", "I;16", "F")
_INTERNAL = (str(Path(__file__).parent), str(Path(torch.__file__).parent))


def _caller_stacklevel() -> int:
    """``warnings.warn``'s stacklevel, from the caller of this function, of the first frame
    outside this package and torch (whose decorators add frames): the user's line."""
    frame, level = sys._getframe(1), 1
    while frame.f_back is not None and frame.f_code.co_filename.startswith(_INTERNAL):
        frame, level = frame.f_back, level + 1
    return level


def _check_pixels(name: str, pixels, kind: str) -> None:
    """Pixels (an array or a tensor) are finite integers or floats in [0, 255]. ``kind`` is
    numpy's dtype kind. Above 255 an image is most likely 16-bit, below 0 normalised, and a
    float one at most 1 in [0, 1]; NaN or infinite pixels show in the extremes."""
    if kind not in "uif":
        raise TypeError(f"{name} has {pixels.dtype} pixels; expected uint8 or float values in [0, 255]")
    smallest, largest = (0, 0) if 0 in pixels.shape else (pixels.min().item(), pixels.max().item())
    if not (math.isfinite(smallest) and math.isfinite(largest)):
        raise ValueError(f"{name} has NaN or infinite pixels")
    if largest > 255:
        raise ValueError(f"{name} has values up to {largest:g}, not 0..255: convert 16-bit images to 8 bits "
                         "(aauformer.io.read_image does)")
    if smallest < 0:
        raise ValueError(f"{name} has values down to {smallest:g}, not 0..255: pass images here; normalised "
                         "tensors go to the model's forward")
    if kind == "f" and 0 < largest <= 1:
        warnings.warn(f"{name} is a float image with values up to {largest:g}: pixels are expected in "
                      "[0, 255]; multiply [0, 1] images by 255", stacklevel=_caller_stacklevel())


def to_batch(image, name: str = "image") -> tuple[torch.Tensor, bool]:
    """A float [N, 3, H, W] tensor in [0, 255] and whether the input was a single image.

    Accepts numpy/PIL images as HW, HWC (C = 1, 3 or 4; alpha dropped, gray repeated) or
    NHWC, and tensors as CHW or NCHW, of integers or floats in [0, 255].
    """
    if isinstance(image, torch.Tensor):
        t = image.detach()
        kind = "f" if t.is_floating_point() else "c" if t.is_complex() else "b" if t.dtype == torch.bool else "i"
        _check_pixels(name, t, kind)
        if t.dim() == 3:
            t, single = t[None], True
        elif t.dim() == 4:
            single = False
        else:
            raise ValueError(f"{name} tensor must be [3, H, W] or [N, 3, H, W], got {tuple(t.shape)}")
        if t.shape[1] == 1:
            t = t.expand(-1, 3, -1, -1)
        if t.shape[1] != 3:
            raise ValueError(f"{name} tensor must have 1 or 3 channels, got shape {tuple(t.shape)}")
        return t.float(), single
    if type(image).__module__.startswith("PIL.") and getattr(image, "mode", None) not in PIL_MODES_AS_IS:
        image = image.convert("RGB")  # palette, CMYK, YCbCr, LA, 1-bit...: their arrays are not RGB pixels
    array = np.asarray(image)
    if array.dtype == object or array.ndim not in (2, 3, 4):
        raise ValueError(f"{name} must be an image array HW, HWC or NHWC, got shape {array.shape}")
    _check_pixels(name, array, array.dtype.kind)
    single = array.ndim in (2, 3)
    if array.ndim == 2:
        array = array[..., None]
    if single:
        array = array[None]
    channels = array.shape[-1]
    if channels == 4:
        array = array[..., :3]
    elif channels == 1:
        array = np.repeat(array, 3, axis=-1)
    elif channels != 3:
        raise ValueError(f"{name} must have 1, 3 or 4 channels, got shape {np.asarray(image).shape}")
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32)).permute(0, 3, 1, 2), single
