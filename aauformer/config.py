"""Model configuration (SPEC §2) and the three named sizes of the paper."""
from __future__ import annotations

import dataclasses
import numbers
import operator
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Optional

SKIP_POSITIONS = ("before_cross", "after_cross")
RSTB_CONVS = ("1conv", "3conv")
STRIDES = (1, 2, 3, 4)
LEVELS = 4


@dataclass
class AAUformerConfig:
    """Hyper-parameters of AAUformer; the defaults are the ``base`` model.

    Channels at level ℓ are ``embed_dim · 2^ℓ`` with ``num_heads[ℓ]`` heads (head dim 16 at
    the defaults). The three sizes differ in ``blocks_per_rstb`` (``base`` 2, ``middle`` 4,
    ``large`` 6) and in ``mlp_ratio`` (2, 3, 3.25), chosen so that the parameter counts land at
    the paper's (``PAPER_PARAMETERS_M``). ``recompute`` changes neither weights nor outputs:
    under autograd the context adjustment's residual blocks and occlusion branch, each Swin
    block's attention branch (norm, qkv, window attention, projection, residual add and second
    norm) and each MLP run again in the backward pass instead of keeping their activations
    (fused model at a 384×768 crop in bf16, counted with saved-tensor hooks: ≈ 1.46 GB →
    0.58 GB kept for the backward; the cost is that work done twice, and the checkpoints'
    host work).
    """

    embed_dim: int = 48
    num_heads: tuple = (3, 6, 12, 24)
    blocks_per_rstb: int = 2
    window: int = 7
    mlp_ratio: float = 2.0
    rstb_conv: str = "3conv"
    ape: bool = True
    ape_grid: tuple = (32, 64)
    rpe: bool = True
    skips: int = 3
    skip_position: str = "before_cross"
    stride: int = 3
    temperature: float = 10000.0
    sinkhorn_iters: int = 10
    cal_blocks: int = 8
    cal_features: int = 16
    cal_expansion: int = 4
    recompute: bool = True
    backend: Optional[str] = None

    def __post_init__(self):
        for field in dataclasses.fields(self):
            setattr(self, field.name, _checked_type(field.name, field.type, getattr(self, field.name)))
        if len(self.num_heads) != LEVELS:
            raise ValueError(f"num_heads needs one entry per level ({LEVELS}), got {self.num_heads}")
        for level, heads in enumerate(self.num_heads):
            channels = self.embed_dim * 2**level
            if heads < 1 or channels % heads:
                raise ValueError(f"level {level}: {channels} channels do not split into {heads} heads")
        if self.embed_dim % 2:
            raise ValueError(f"embed_dim must be even (sin/cos pairs), got {self.embed_dim}")
        if self.blocks_per_rstb < 1 or self.window < 1:
            raise ValueError("blocks_per_rstb and window must be >= 1")
        if len(self.ape_grid) != 2 or min(self.ape_grid) < 1:
            raise ValueError(f"ape_grid must be two sizes >= 1 (rows, columns), got {self.ape_grid}")
        if not (self.mlp_ratio > 0 and self.temperature > 0):
            raise ValueError(f"mlp_ratio and temperature must be > 0, got {self.mlp_ratio} and {self.temperature}")
        if self.sinkhorn_iters < 0 or self.cal_blocks < 0 or self.cal_features < 1 or self.cal_expansion < 1:
            raise ValueError("sinkhorn_iters and cal_blocks must be >= 0, cal_features and cal_expansion >= 1")
        if self.rstb_conv not in RSTB_CONVS:
            raise ValueError(f"rstb_conv must be one of {RSTB_CONVS}, got {self.rstb_conv!r}")
        if not 0 <= self.skips <= 3:
            raise ValueError(f"skips must be 0..3, got {self.skips}")
        if self.skip_position not in SKIP_POSITIONS:
            raise ValueError(f"skip_position must be one of {SKIP_POSITIONS}, got {self.skip_position!r}")
        if self.stride not in STRIDES:
            raise ValueError(f"stride must be one of {STRIDES}, got {self.stride}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "AAUformerConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown AAUformerConfig fields: {sorted(unknown)}")
        return cls(**values)


def checked_stride(stride) -> int:
    """``stride`` as an int of :data:`STRIDES` (integers of any kind, not bools or floats)."""
    try:
        value = None if isinstance(stride, bool) else operator.index(stride)
    except TypeError:
        value = None
    if value not in STRIDES:
        raise ValueError(f"stride must be one of {STRIDES}, got {stride!r}")
    return value


def _checked_type(name: str, annotation: str, value):
    """``value`` as field ``name`` of type ``annotation`` holds it (ints as floats, sequences as
    tuples), or a ValueError naming the field and the type it needs."""
    if annotation == "Optional[str]" and value is None:
        return value
    expected = {"bool": "True or False", "int": "an integer", "float": "a number", "str": "a string",
                "Optional[str]": "a string or None", "tuple": "a sequence of integers"}[annotation]
    integer = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if annotation == "bool" and isinstance(value, bool):
        return value
    if annotation == "int" and integer:
        return int(value)
    if annotation == "float" and (integer or isinstance(value, numbers.Real) and not isinstance(value, bool)):
        return float(value)
    if annotation in ("str", "Optional[str]") and isinstance(value, str):
        return value
    if annotation == "tuple" and isinstance(value, Iterable) and not isinstance(value, (str, bytes)):
        items = tuple(value)
        if all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in items):
            return tuple(int(v) for v in items)
    raise ValueError(f"{name} must be {expected}, got {value!r}")


PRESETS = {
    "base": dict(blocks_per_rstb=2),
    "middle": dict(blocks_per_rstb=4, mlp_ratio=3.0),
    "large": dict(blocks_per_rstb=6, mlp_ratio=3.25),
}
PAPER_PARAMETERS_M = {"base": 10.8, "middle": 20.3, "large": 29.8}


def preset(name: str, **overrides) -> AAUformerConfig:
    if name not in PRESETS:
        raise ValueError(f"model name must be one of {tuple(PRESETS)}, got {name!r}")
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(AAUformerConfig)})
    if unknown:
        known = ", ".join(f.name for f in dataclasses.fields(AAUformerConfig))
        raise ValueError(f"unknown model config field(s) {', '.join(unknown)}; the fields are: {known}")
    return AAUformerConfig(**{**PRESETS[name], **overrides})
