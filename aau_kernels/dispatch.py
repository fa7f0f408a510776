"""Backend registry and selection (SPEC §1).

Every op has implementations registered per backend. A call picks one in this order:
the explicit ``backend=`` argument, else the process default (``set_backend`` /
``use_backend``), else the ``AAU_BACKEND`` environment variable, else ``"auto"``
(CUDA tensor -> triton; CPU tensor -> cpp if built, else torch).

A backend that is not installed or cannot serve a call (its ``unsupported`` hook gives a
reason) hands the call to the next one in ``FALLBACK_ORDER``; each distinct fallback is
reported once through :mod:`warnings`. ``torch`` serves every call.
"""
from __future__ import annotations

import contextlib
import importlib
import os
import warnings
from dataclasses import dataclass
from typing import Callable, Iterator, Optional

import torch

FALLBACK_ORDER = ("triton", "cpp", "torch")
BACKEND_NAMES = ("auto",) + FALLBACK_ORDER
ENV_VAR = "AAU_BACKEND"


@dataclass(frozen=True)
class Implementation:
    fn: Callable
    # Returns None when the backend can serve the call, else a short reason.
    unsupported: Callable[..., Optional[str]]


def _always_supported(*args, **kwargs) -> Optional[str]:
    return None


_registry: dict[str, dict[str, Implementation]] = {}
_default: Optional[str] = None
_warned: set[tuple] = set()


def register(op: str, backend: str, fn: Callable, unsupported: Optional[Callable] = None) -> None:
    """Register ``fn`` as the ``backend`` implementation of ``op``.

    ``fn`` takes the op's validated arguments (tensors first, then keyword options);
    ``unsupported`` takes the same arguments and returns a reason string when it cannot serve.
    """
    if backend not in FALLBACK_ORDER:
        raise ValueError(f"backend must be one of {FALLBACK_ORDER}, got {backend!r}")
    _registry.setdefault(op, {})[backend] = Implementation(fn, unsupported or _always_supported)


# Modules whose absence only means "this backend is not installed here".
OPTIONAL_MODULES = ("triton", "aau_kernels._C")


# Why the built extension did not load, once it failed (the cpp backend is then off).
_extension_error: Optional[str] = None


def load_backends(package: str) -> None:
    """Import ``<package>.triton`` and ``<package>.cpp``, which register those backends.

    A backend whose module, or whose dependency (Triton, the built extension), is missing is
    skipped. An extension that is there but does not load (built against another torch, say)
    turns the cpp backend off with one warning. Any other import error propagates.
    """
    global _extension_error
    for backend in ("triton", "cpp"):
        module = f"{package}.{backend}"
        if backend == "cpp" and _extension_error:
            continue
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name not in OPTIONAL_MODULES + (module,):
                raise
        except ImportError as err:
            if not os.path.basename(err.path or "").startswith("_C."):
                raise
            _extension_error = f"{err.path}: {err}"
            warnings.warn(f"aau_kernels: the C++ extension does not load, so the cpp backend is off ({err}). "
                          "Rebuild it against the installed torch: pip install --no-build-isolation -e .",
                          stacklevel=2)


def _check_name(name: str, what: str) -> str:
    if name not in BACKEND_NAMES:
        raise ValueError(f"{what} must be one of {BACKEND_NAMES}, got {name!r}")
    return name


def available_backends() -> list[str]:
    """Backends with at least one registered op, in fallback order (torch last)."""
    present = {b for impls in _registry.values() for b in impls}
    return [b for b in FALLBACK_ORDER if b in present]


def set_backend(name: Optional[str]) -> None:
    """Set the process default backend; ``None`` returns to ``AAU_BACKEND`` / ``"auto"``."""
    global _default
    _default = None if name is None else _check_name(name, "backend")


def get_backend() -> str:
    """The process default backend name (possibly ``"auto"``)."""
    if _default is not None:
        return _default
    env = os.environ.get(ENV_VAR)
    if env:
        return _check_name(env, f"the {ENV_VAR} environment variable")
    return "auto"


@contextlib.contextmanager
def use_backend(name: Optional[str]) -> Iterator[None]:
    """Temporarily set the process default backend."""
    global _default
    previous = _default
    set_backend(name)
    try:
        yield
    finally:
        _default = previous


def backend_for(device: torch.device, backend: Optional[str] = None) -> str:
    """The backend name a call on ``device`` asks for first (``"auto"`` resolved)."""
    name = _check_name(backend, "backend") if backend is not None else get_backend()
    return _auto(device) if name == "auto" else name


def _auto(device: torch.device) -> str:
    if device.type == "cuda":
        return "triton"
    return "cpp" if "cpp" in available_backends() else "torch"


def _warn_once(op: str, requested: str, served: str, reason: str) -> None:
    key = (op, requested, served, reason)
    if key in _warned:
        return
    _warned.add(key)
    warnings.warn(
        f"aau_kernels.{op}: backend {requested!r} cannot serve this call ({reason}); "
        f"using {served!r} instead",
        RuntimeWarning,
        stacklevel=4,
    )


def resolve(op: str, backend: Optional[str], device: torch.device, args: tuple, kwargs: dict) -> Callable:
    """The implementation of ``op`` that serves this call, after the fallback rule."""
    name = backend_for(device, backend)
    impls = _registry[op]
    first_reason = None
    for candidate in FALLBACK_ORDER[FALLBACK_ORDER.index(name):]:
        impl = impls.get(candidate)
        if impl is None:
            reason = f"the {candidate} backend is not installed or not built"
        else:
            reason = impl.unsupported(*args, **kwargs)
        if reason is None:
            if candidate != name:
                _warn_once(op, name, candidate, first_reason)
            return impl.fn
        first_reason = first_reason or reason
    raise RuntimeError(f"aau_kernels.{op}: no backend can serve this call ({first_reason})")
