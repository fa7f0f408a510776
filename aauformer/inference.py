"""Shared by ``predict``, ``evaluate`` and ``demo``: device and model loading, precision,
resizing inputs with the disparity scaled back to the original width, and tiling into row bands."""
from __future__ import annotations

import argparse
import contextlib
import copy
import warnings
from typing import Optional

import cv2
import numpy as np
import torch
import torch.nn as nn
from torch.nn.utils import parametrize

from .checkpoint import load_checkpoint
from .config import checked_stride
from .graphs import CudaGraphForward
from .model import MIN_SIZE, AAUformer, Prediction, build_model
from .swin import PatchEmbed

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


def autocast_weights(model: nn.Module, dtype: torch.dtype) -> nn.Module:
    """A copy of ``model`` for inference under ``torch.autocast(dtype=dtype)``, with the same
    outputs and without the weight casts: autocast casts every convolution and linear weight to
    ``dtype`` on every forward (333 casting kernels a forward of the base model; issuing them
    is about a fifth of the host's time in eager inference on an H100), so the copy stores those weights
    in ``dtype`` already, weight-normalised ones computed once first. Casting commutes with what
    the model does to a weight before the convolution (slicing, zero padding, concatenation, a
    matmul that autocast runs in ``dtype`` too), so under that autocast the outputs are
    identical; without it the copy's half-precision weights meet float32 inputs and fail. The
    norms, position tables and transport parameter stay float32 as they were. The argument
    holds for this model's modules: a parametrisation other than on a plain Conv2d's weight,
    or a module hook, is refused. The copy is for inference only (its state_dict differs)."""
    model = copy.deepcopy(model).eval()
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            if parametrize.is_parametrized(child):
                if type(child).__mro__[1] is not nn.Conv2d or set(child.parametrizations) != {"weight"}:
                    raise ValueError(f"autocast_weights bakes parametrised Conv2d weights only, {name!r} is a "
                                     f"{type(child).__mro__[1].__name__} parametrising {sorted(child.parametrizations)}")
                setattr(parent, name, _plain_conv(child))
    for name, module in model.named_modules():
        if module._forward_hooks or module._forward_pre_hooks:
            raise ValueError(f"autocast_weights copies no module hooks, {name!r} has some")
        if isinstance(module, (nn.Conv2d, nn.Linear, PatchEmbed)):
            for attr in ("weight", "bias"):
                param = getattr(module, attr)
                if param is not None:
                    param.data = param.data.to(dtype)
    for param in model.parameters():
        param.requires_grad_(False)
        param.grad = None  # (a training model's gradients came along)
    return model


def _plain_conv(conv: nn.Conv2d) -> nn.Conv2d:
    """A plain ``nn.Conv2d`` holding ``conv``'s computed (parametrised) weight. (Removing the
    parametrisation instead would edit its class, which a deep copy shares with the original.)"""
    plain = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                      conv.dilation, conv.groups, conv.bias is not None, conv.padding_mode, device=conv.weight.device)
    with torch.no_grad():
        plain.weight.copy_(conv.weight)
        if conv.bias is not None:
            plain.bias.copy_(conv.bias)
    return plain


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


def tiling_step(tile: int, overlap: int, align: int = 1) -> int:
    """Rows from one band's start to the next's; refuses tilings that cannot work."""
    if tile < MIN_SIZE or not 0 <= overlap < tile:
        raise ValueError(f"tile must be at least {MIN_SIZE} rows and the overlap in [0, tile), got tile {tile}, "
                         f"overlap {overlap}")
    step = (tile - overlap) // align * align
    if step == 0:
        raise ValueError(f"tile {tile} minus overlap {overlap} must be at least the stride {align}")
    return step


def row_bands(height: int, tile: int, overlap: int, align: int = 1) -> list[tuple[int, int]]:
    """``[start, stop)`` row ranges of ``tile`` rows (the last up to ``align - 1`` more) that cover
    ``height`` rows: starts are multiples of ``align``, neighbours share at least ``overlap`` rows,
    the last band ends at the bottom."""
    step = tiling_step(tile, overlap, align)
    if tile >= height:
        return [(0, height)]
    last = (height - tile) // align * align
    return [(start, start + tile) for start in range(0, last, step)] + [(last, height)]


def band_weights(bands: list[tuple[int, int]]) -> list[np.ndarray]:
    """Per band, per row, its blending weight: 1 inside, ramping down linearly across the rows it
    shares with the band above or below, so overlapping predictions fade into each other."""
    weights = []
    for i, (start, stop) in enumerate(bands):
        above = bands[i - 1][1] - start if i > 0 else 0
        below = stop - bands[i + 1][0] if i + 1 < len(bands) else 0
        rows = np.arange(start, stop, dtype=np.float64)
        weights.append(np.minimum.reduce([np.ones_like(rows), (rows - start + 1) / (above + 1),
                                          (stop - rows) / (below + 1)]))
    return weights


def add_size_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of :class:`Predictor` that bound the size the model runs at."""
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--scale", type=float, default=None, help="run at this scale; disparity rescaled to the input")
    size.add_argument("--max_size", type=int, default=None, help="shrink so the longer side is at most this")
    parser.add_argument("--tile", type=int, default=None, metavar="ROWS",
                        help="run taller images in overlapping full-width bands of this many rows (less memory)")
    parser.add_argument("--tile_overlap", type=int, default=None, metavar="ROWS",
                        help="rows shared by neighbouring bands (default: a quarter of --tile)")
    parser.add_argument("--cuda_graph", action="store_true",
                        help="replay the model from a CUDA graph captured per image size (faster on a GPU for "
                             "images of one size; each size kept costs about one forward's memory)")


def predictor_from_args(model: AAUformer, args: argparse.Namespace) -> "Predictor":
    return Predictor(model, args.stride, args.precision, args.scale, args.max_size, args.tile, args.tile_overlap,
                     args.cuda_graph)


class Predictor:
    """``predictor(left, right)`` for uint8 RGB arrays of one size -> full-resolution
    :class:`Prediction`. Inputs resized by ``scale``/``max_size`` are run at the smaller size;
    the disparity is resized back and multiplied by the width ratio, so it is always in pixels
    of the original image.

    ``tile`` (rows, at the size the model runs at) splits taller images into full-width bands that
    overlap by ``tile_overlap`` rows (default a quarter of ``tile``), run one at a time and
    blended: epipolar lines stay whole, memory grows with the band instead of the image, and
    only vertical context beyond a band is lost.

    ``cuda_graph`` replays the model from CUDA graphs (:class:`CudaGraphForward`; a CUDA model
    only): the same outputs, without the host's per-kernel launch cost. With a half
    ``precision`` the predictor runs :func:`autocast_weights`'s copy of ``model``, made here:
    weights loaded into ``model`` later are not seen."""

    def __init__(self, model: AAUformer, stride: int = 3, precision: str = "fp32",
                 scale: Optional[float] = None, max_size: Optional[int] = None,
                 tile: Optional[int] = None, tile_overlap: Optional[int] = None, cuda_graph: bool = False):
        self.model, self.stride, self.precision = model, checked_stride(stride), precision
        self.scale, self.max_size = scale, max_size
        if tile is None and tile_overlap is not None:
            raise ValueError("tile_overlap needs tile")
        self.tile = tile
        self.tile_overlap = tile // 4 if tile is not None and tile_overlap is None else tile_overlap
        if tile is not None:
            tiling_step(tile, self.tile_overlap, stride)  # refuses a bad tiling before any image
        self.device = next(model.parameters()).device
        autocast(self.device, precision)  # validates the name
        if self.device.type == "cpu" and precision != "fp32":
            warnings.warn(f"--precision {precision} on the CPU runs far slower than fp32 (autocast falls back "
                          "to unfused half-precision kernels there); fp32 is the CPU choice", stacklevel=2)
        resize_factor(1, 1, scale, max_size)  # and the sizes, once rather than per pair
        if cuda_graph and tile is not None:
            raise ValueError("cuda_graph and tile do not combine: every band (its rows place it in the image) "
                             "would keep a graph and its memory, the memory tiling is there to save")
        # The model under half-precision autocast, with its weights cast once (same outputs).
        dtype = PRECISIONS[precision]
        self.runner = model if dtype is None else autocast_weights(model, dtype)
        self.graphed = {"forward": CudaGraphForward(self.runner, outputs=("disp", "occ"))} if cuda_graph else {}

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
            pred = self._predict_bands(left, right)
        if size == (w, h):
            return pred
        disparity = cv2.resize(pred.disparity, (w, h), interpolation=cv2.INTER_LINEAR) * (w / size[0])
        occlusion = cv2.resize(pred.occlusion, (w, h), interpolation=cv2.INTER_LINEAR)
        return Prediction(disparity.astype(np.float32), occlusion.astype(np.float32))

    def _predict_bands(self, left: np.ndarray, right: np.ndarray) -> Prediction:
        height = left.shape[0]
        if self.tile is None or self.tile >= height:
            return self.runner.predict(left, right, stride=self.stride, **self.graphed)
        bands = row_bands(height, self.tile, self.tile_overlap, self.stride)
        disparity, occlusion = np.zeros(left.shape[:2]), np.zeros(left.shape[:2])
        total = np.zeros((height, 1))
        for (start, stop), weight in zip(bands, band_weights(bands)):
            pred = self.runner.predict(left[start:stop], right[start:stop], stride=self.stride,
                                      image_rows=(start, height))
            weight = weight[:, None]
            disparity[start:stop] += weight * pred.disparity
            occlusion[start:stop] += weight * pred.occlusion
            total[start:stop] += weight
        return Prediction((disparity / total).astype(np.float32), (occlusion / total).astype(np.float32))
