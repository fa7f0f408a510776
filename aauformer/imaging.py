"""Conversion of user images (numpy, PIL, tensors in [0, 255]) to normalised model input."""
from __future__ import annotations

import warnings

import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def normalize(images: torch.Tensor) -> torch.Tensor:
    """[N, 3, H, W] in [0, 255] -> ImageNet-normalised float32."""
    mean = torch.tensor(IMAGENET_MEAN, device=images.device).view(1, 3, 1, 1) * 255
    std = torch.tensor(IMAGENET_STD, device=images.device).view(1, 3, 1, 1) * 255
    return (images.float() - mean) / std


def _check_pixels(name: str, dtype, kind: str, maximum) -> None:
    """Pixels are integers or floats in [0, 255]. ``kind`` is numpy's dtype kind; ``maximum()``
    gives the largest value: above 255 an integer image is 16-bit, at most 1 a float one is
    most likely in [0, 1]."""
    if kind not in "uif":
        raise TypeError(f"{name} has {dtype} pixels; expected uint8 or float values in [0, 255]")
    largest = maximum()
    if kind in "ui" and largest > 255:
        raise ValueError(f"{name} has values up to {largest}, not 0..255: convert 16-bit images to 8 bits "
                         "(aauformer.io.read_image does)")
    if kind == "f" and 0 < largest <= 1:
        warnings.warn(f"{name} is a float image with values up to {largest:g}: pixels are expected in "
                      "[0, 255]; multiply [0, 1] images by 255", stacklevel=4)


def to_batch(image, name: str = "image") -> tuple[torch.Tensor, bool]:
    """A float [N, 3, H, W] tensor in [0, 255] and whether the input was a single image.

    Accepts numpy/PIL images as HW, HWC (C = 1, 3 or 4; alpha dropped, gray repeated) or
    NHWC, and tensors as CHW or NCHW, of integers or floats in [0, 255].
    """
    if isinstance(image, torch.Tensor):
        t = image.detach()
        kind = "f" if t.is_floating_point() else "c" if t.is_complex() else "b" if t.dtype == torch.bool else "i"
        _check_pixels(name, t.dtype, kind, lambda: t.max().item() if t.numel() else 0)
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
    array = np.asarray(image)
    if array.dtype == object or array.ndim not in (2, 3, 4):
        raise ValueError(f"{name} must be an image array HW, HWC or NHWC, got shape {array.shape}")
    _check_pixels(name, array.dtype, array.dtype.kind, lambda: array.max().item() if array.size else 0)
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
