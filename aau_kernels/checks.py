"""Argument validation shared by the public ops: one message style for every backend."""
from __future__ import annotations

import math
from typing import Optional

import torch

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def tensor(name: str, t, ndim: int, layout: str) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != ndim:
        raise ValueError(f"{name} must have shape {layout} ({ndim} dims), got {tuple(t.shape)}")
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must have a floating dtype in {FLOAT_DTYPES}, got {t.dtype}")
    if t.numel() == 0:
        raise ValueError(f"{name} must not be empty, got shape {tuple(t.shape)}")
    return t


def float_dtype(name: str, dtype) -> torch.dtype:
    """``dtype``, a dtype argument (not a tensor's), if it is one of :data:`FLOAT_DTYPES`."""
    if dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be one of {FLOAT_DTYPES}, got {dtype!r}")
    return dtype


def rows(name: str, t, features: str) -> torch.Tensor:
    """``t`` as a ``[..., features]`` tensor: any number of leading dims, the last one the features."""
    if isinstance(t, torch.Tensor) and t.dim() == 0:
        raise ValueError(f"{name} must have a {features} dimension ([..., {features}]), got a 0-dimensional tensor")
    return tensor(name, t, t.dim() if isinstance(t, torch.Tensor) else 1, f"[..., {features}]")


def vector(name: str, t, size: int, source: str = "") -> torch.Tensor:
    """``t`` as a ``[size]`` tensor; ``source`` says where the size comes from (for the message)."""
    tensor(name, t, 1, f"[{size}]")
    if t.shape[0] != size:
        raise ValueError(f"{name} must have shape [{size}]{f' ({source})' if source else ''}, got {tuple(t.shape)}")
    return t


def positive_float(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{name} must be a positive float, got {value!r}")
    return float(value)


def norm_prologue(norm_weight, norm_bias, size: int, eps) -> None:
    """The optional layer norm a fused product applies to its input first: weight and bias
    ``[size]`` (x's last dimension), both or neither, and a positive eps."""
    if (norm_weight is None) != (norm_bias is None):
        raise ValueError("norm_weight and norm_bias go together: pass both or neither")
    if norm_weight is not None:
        vector("norm_weight", norm_weight, size, "x's last dimension")
        vector("norm_bias", norm_bias, size, "x's last dimension")
        positive_float("eps", eps)


def exact_shape(name: str, t, shape: tuple, layout: str) -> torch.Tensor:
    """``t`` with exactly ``shape`` (no broadcasting: a residual the output is added to)."""
    tensor(name, t, len(shape), layout)
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {layout} = {list(shape)}, got {tuple(t.shape)}")
    return t


def on_device_of(x_name: str, x: torch.Tensor, named: dict) -> None:
    """Every tensor of ``named`` (None entries skipped) on x's device."""
    for name, t in named.items():
        if t is not None and t.device != x.device:
            raise ValueError(f"{name} is on {t.device} but {x_name} is on {x.device}")


def same_shape(a_name: str, a: torch.Tensor, b_name: str, b: torch.Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{a_name} and {b_name} must have the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")


def same_device_dtype(named: dict) -> None:
    (first_name, first), *rest = named.items()
    for name, t in rest:
        if t.device != first.device:
            raise ValueError(f"{name} is on {t.device} but {first_name} is on {first.device}")
        if t.dtype != first.dtype:
            raise TypeError(f"{name} has dtype {t.dtype} but {first_name} has dtype {first.dtype}")


def positive_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def scale(value: Optional[float], head_dim: int) -> float:
    if value is None:
        return head_dim ** -0.5
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"scale must be a float or None, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError(f"scale must be finite, got {value}")
    return float(value)


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """References compute in float32, or float64 for float64 inputs (SPEC §3)."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def writable(name: str, t: torch.Tensor, inputs: dict) -> None:
    """``t``, which an op overwrites, has no two elements in one place and shares no memory with
    the op's other tensors (kernels read those while writing ``t``). Eager calls only: traced
    tensors have no memory to compare."""
    if torch.compiler.is_compiling():
        return
    if torch._debug_has_internal_overlap(t) == 1:  # 1: overlaps for certain (2: cannot tell, e.g. slices)
        raise ValueError(f"{name} must not have overlapping elements (e.g. an expanded view), got strides {t.stride()}")
    storage = t.untyped_storage().data_ptr()
    for other_name, other in inputs.items():
        if other.untyped_storage().data_ptr() == storage:
            raise ValueError(f"{name} shares memory with {other_name}; pass a separate buffer")
