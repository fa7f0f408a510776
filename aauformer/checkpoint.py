"""Checkpoints as one safetensors file: weights plus the config as JSON metadata (no pickle)."""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Union

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .config import AAUformerConfig

CONFIG_KEY = "aauformer_config"
FORMAT_KEY = "aauformer_format"
FORMAT = "1"


def save_checkpoint(model: torch.nn.Module, path: Union[str, os.PathLike], overwrite: bool = False,
                    metadata: dict | None = None) -> Path:
    """Write ``model``'s weights and config to ``path`` (``.safetensors``).

    Refuses to replace an existing file unless ``overwrite``; writes to a temporary file
    first so an interrupted save never leaves a truncated checkpoint.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    meta.update({CONFIG_KEY: json.dumps(model.cfg.to_dict()), FORMAT_KEY: FORMAT})
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)
    return path


def read_safetensors(path: Path, what: str) -> tuple[dict, dict]:
    """(metadata, tensors) of a safetensors file; a ValueError naming ``what`` it should be
    where it is not readable."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}, {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:  # safetensors raises its own error types for corrupt headers
        raise ValueError(f"{path} is not a readable {what}: {err}") from err


def read_checkpoint(path: Union[str, os.PathLike]) -> tuple[AAUformerConfig, dict, dict]:
    """(config, state_dict, metadata) of a checkpoint written by :func:`save_checkpoint`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    meta, state = read_safetensors(path, "safetensors checkpoint")
    if CONFIG_KEY not in meta:
        raise ValueError(f"{path} has no AAUformer config in its metadata (not written by save_checkpoint)")
    try:
        cfg = AAUformerConfig.from_dict(json.loads(meta[CONFIG_KEY]))
    except (ValueError, TypeError) as err:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{path} has an unreadable AAUformer config: {err}") from err
    return cfg, state, meta


def load_checkpoint(path: Union[str, os.PathLike], map_location: Union[str, torch.device] = "cpu", **overrides):
    """Build the model a checkpoint describes and load its weights.

    ``overrides`` change config fields that do not affect the weights (e.g. ``backend``).
    """
    from .model import AAUformer

    cfg, state, _ = read_checkpoint(path)
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(cfg)})
    if unknown:
        raise ValueError(f"unknown AAUformerConfig field(s) {', '.join(map(repr, unknown))}")
    model = AAUformer(dataclasses.replace(cfg, **overrides))
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        def shapes(config: AAUformerConfig) -> dict:
            return {k: v.shape for k, v in AAUformer(config).state_dict().items()}

        own = shapes(cfg)
        if own != {k: v.shape for k, v in state.items()}:
            raise ValueError(f"{path}: its weights do not match the model its own config describes: "
                             f"{str(err).splitlines()[-1].strip()}") from err
        changed = {k: v for k, v in overrides.items()
                   if getattr(cfg, k) != v and shapes(dataclasses.replace(cfg, **{k: v})) != own}
        raise ValueError(f"{path}: the override(s) {changed} change the model's weights; only settings that keep "
                         f"them (e.g. backend, sinkhorn_iters) can change a checkpoint's model") from err
    return model.to(map_location)
