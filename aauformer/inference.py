"""Shared by ``predict``, ``evaluate`` and ``demo``: device and model loading, precision, and
resizing inputs with the disparity scaled back to the original width."""
from __future__ import annotations

import contextlib
import warnings
from typing import Optional

import cv2
import numpy as np
import torch

from .checkpoint import load_checkpoint
from .model import MIN_SIZE, AAUformer, Prediction, build_model

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
BACKENDS = ("auto", "torch", "cpp", "triton")


def resolve_device(name: str = "auto") -> torch.device:
    """``auto`` = CUDA when available, else CPU; a named CUDA device must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:  # torch lists every device type it knows; name ours
        raise ValueError(f"unknown device {name!r}; use auto, cpu, cuda or cuda:N") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available (use --device cpu)")
    return device


def load_model(checkpoint: Optional[str], device: torch.device, backend: Optional[str] = None,
               model_name: str = "base", seed: int = 0) -> tuple[AAUformer, bool]:
    """(model in eval mode, trained?). Without a checkpoint: ``model_name`` with random weights
    from ``seed``. ``backend`` ``auto``/None lets the dispatcher choose per device."""
    backend = None if backend in (None, "auto") else backend
    if checkpoint:
        return load_checkpoint(checkpoint, map_location=device, backend=backend).eval(), True
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build_model(model_name, backend=backend)
    return model.to(device).eval(), False


def autocast(device: torch.device, precision: str):
    """Autocast context for ``precision`` (``fp32``: none)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {tuple(PRECISIONS)}, got {precision!r}")
    dtype = PRECISIONS[precision]
    return contextlib.nullcontext() if dtype is None else torch.autocast(device.type, dtype=dtype)


def resize_factor(height: int, width: int, scale: Optional[float] = None, max_size: Optional[int] = None) -> float:
    """``scale`` if given, else shrink so the longer side is at most ``max_size`` (never enlarge)."""
    if scale is not None and max_size is not None:
        raise ValueError("give --scale or --max_size, not both")
    if scale is not None:
        if scale <= 0:
            raise ValueError(f"scale must be positive, got {scale}")
        return float(scale)
    if max_size is not None:
        if max_size <= 0:
            raise ValueError(f"max_size must be positive, got {max_size}")
        return min(1.0, max_size / max(height, width))
    return 1.0


class Predictor:
    """``predictor(left, right)`` for uint8 RGB arrays of one size -> full-resolution
    :class:`Prediction`. Inputs resized by ``scale``/``max_size`` are run at the smaller size;
    the disparity is resized back and multiplied by the width ratio, so it is always in pixels
    of the original image."""

    def __init__(self, model: AAUformer, stride: int = 3, precision: str = "fp32",
                 scale: Optional[float] = None, max_size: Optional[int] = None):
        self.model, self.stride, self.precision = model, stride, precision
        self.scale, self.max_size = scale, max_size
        self.device = next(model.parameters()).device
        autocast(self.device, precision)  # validates the name
        if self.device.type == "cpu" and precision != "fp32":
            warnings.warn(f"--precision {precision} on the CPU runs far slower than fp32 (autocast falls back "
                          "to unfused half-precision kernels there); fp32 is the CPU choice", stacklevel=2)
        resize_factor(1, 1, scale, max_size)  # and the sizes, once rather than per pair

    def __call__(self, left: np.ndarray, right: np.ndarray) -> Prediction:
        if left.shape[:2] != right.shape[:2]:
            raise ValueError(f"left image is {left.shape[1]}x{left.shape[0]} but right image is "
                             f"{right.shape[1]}x{right.shape[0]}; a rectified pair has one size")
        h, w = left.shape[:2]
        factor = resize_factor(h, w, self.scale, self.max_size)
        size = (max(MIN_SIZE, round(w * factor)), max(MIN_SIZE, round(h * factor)))
        if size != (w, h):
            interpolation = cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR
            left, right = (cv2.resize(x, size, interpolation=interpolation) for x in (left, right))
        with autocast(self.device, self.precision):
            pred = self.model.predict(left, right, stride=self.stride)
        if size == (w, h):
            return pred
        disparity = cv2.resize(pred.disparity, (w, h), interpolation=cv2.INTER_LINEAR) * (w / size[0])
        occlusion = cv2.resize(pred.occlusion, (w, h), interpolation=cv2.INTER_LINEAR)
        return Prediction(disparity.astype(np.float32), occlusion.astype(np.float32))
