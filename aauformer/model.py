"""AAUformer: a Swin-Unet of alternating window self-attention and row cross-attention (SPEC §2)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import LEVELS, AAUformerConfig, checked_stride, preset
from .cross import CrossAttention
from .head import RegressionHead
from .imaging import normalize, to_batch
from .swin import RSTB, PatchEmbed, PatchExpand, PatchMerging

MIN_SIZE = 16


class Stage(nn.Module):
    """One level of the U: an RSTB shared by both views, then a cross-attention block."""

    def __init__(self, cfg: AAUformerConfig, level: int):
        super().__init__()
        dim, heads = cfg.embed_dim * 2**level, cfg.num_heads[level]
        self.rstb = RSTB(dim, heads, cfg.blocks_per_rstb, cfg.window, cfg.mlp_ratio, cfg.rstb_conv, cfg.backend,
                         cfg.recompute)
        self.cross = CrossAttention(dim, heads, cfg.rpe, cfg.temperature, cfg.backend)


@dataclass
class Prediction:
    """Full-resolution outputs of :meth:`AAUformer.predict` (left view, pixels)."""

    disparity: np.ndarray
    occlusion: np.ndarray


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


class AAUformer(nn.Module):
    """Stereo matcher: left/right RGB (ImageNet-normalised) -> disparity and occlusion.

    Encoder stages at levels 0, 1, 2 (PatchMerging after each), two bottleneck stages at
    level 3, decoder stages at levels 2, 1, 0 (PatchExpand before each): eight cross-attention
    blocks, the last of which gives the matching scores for the regression head.
    """

    def __init__(self, cfg: Optional[AAUformerConfig] = None):
        super().__init__()
        self.cfg = cfg = cfg or AAUformerConfig()
        dims = [cfg.embed_dim * 2**level for level in range(LEVELS)]
        self.patch_embed = PatchEmbed(3, cfg.embed_dim, cfg.stride, cfg.backend)
        self.ape = nn.Parameter(torch.zeros(1, cfg.embed_dim, *cfg.ape_grid)) if cfg.ape else None
        self.encoder = nn.ModuleList(Stage(cfg, level) for level in range(LEVELS - 1))
        self.merges = nn.ModuleList(PatchMerging(dims[level], cfg.backend) for level in range(LEVELS - 1))
        self.bottleneck = nn.ModuleList(Stage(cfg, LEVELS - 1) for _ in range(2))
        self.decoder_levels = tuple(range(LEVELS - 2, -1, -1))  # 2, 1, 0
        self.expands = nn.ModuleList(PatchExpand(dims[level + 1], cfg.backend) for level in self.decoder_levels)
        self.decoder = nn.ModuleList(Stage(cfg, level) for level in self.decoder_levels)
        # The deepest levels get skips first: skips=1 -> level 2, skips=3 -> levels 2, 1, 0.
        self.skip_levels = self.decoder_levels[: cfg.skips]
        self.skip_fuse = nn.ModuleDict({str(lv): nn.Linear(2 * dims[lv], dims[lv]) for lv in self.skip_levels})
        self.head = RegressionHead(cfg.sinkhorn_iters, cfg.cal_blocks, cfg.cal_features, cfg.cal_expansion, cfg.backend,
                                   cfg.recompute)
        self.apply(_init_weights)
        if self.ape is not None:
            nn.init.trunc_normal_(self.ape, std=0.02)

    def _check_inputs(self, left, right):
        for name, t in (("left", left), ("right", right)):
            if not isinstance(t, torch.Tensor) or t.dim() != 4 or t.shape[1] != 3:
                shape = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                raise ValueError(f"{name} must be a [N, 3, H, W] tensor, got {shape}")
            if not t.is_floating_point():
                raise TypeError(f"{name} must be a floating tensor (ImageNet-normalised), got {t.dtype}")
        if left.shape != right.shape:
            raise ValueError(f"left and right must have the same shape, got {tuple(left.shape)} and {tuple(right.shape)}")
        weight = self.patch_embed.weight
        for name, t in (("left", left), ("right", right)):
            if t.device != weight.device:
                raise ValueError(f"{name} is on {t.device} but the model is on {weight.device}")
            if t.dtype != weight.dtype and not torch.is_autocast_enabled(t.device.type):
                raise TypeError(f"{name} is {t.dtype} but the model's weights are {weight.dtype}; cast the "
                                "images or the model, or run under torch.autocast")
        if min(left.shape[-2:]) < MIN_SIZE:
            raise ValueError(f"images must be at least {MIN_SIZE}×{MIN_SIZE}, got {tuple(left.shape[-2:])}")

    @staticmethod
    def _check_image_rows(image_rows: Optional[tuple[int, int]], h: int, s: int) -> tuple[int, int]:
        if image_rows is None:
            return 0, h
        top, height = image_rows
        if top % s or top < 0 or top + h > height:
            raise ValueError(f"image_rows=(top, height) must place the {h} input rows inside the image with top a "
                             f"multiple of the stride {s}, got {image_rows}")
        return top, height

    def _ape(self, valid_h: int, valid_w: int, grid_h: int, grid_w: int, top: int = 0,
             full_h: Optional[int] = None) -> torch.Tensor:
        """APE resized to the valid low-res region, replicated over the padding, channels-last.
        For a band of rows ``top..`` of a taller grid of ``full_h`` rows: that band of the
        taller grid's APE."""
        full_h = valid_h if full_h is None else full_h
        ape = F.interpolate(self.ape, size=(full_h, valid_w), mode="bilinear", align_corners=False)
        ape = ape[:, :, top:top + valid_h]
        ape = F.pad(ape, (0, grid_w - valid_w, 0, grid_h - valid_h), mode="replicate")
        return ape.permute(0, 2, 3, 1)

    def forward(self, left: torch.Tensor, right: torch.Tensor, stride: Optional[int] = None,
                image_rows: Optional[tuple[int, int]] = None) -> dict:
        """left, right: [N, 3, H, W] ImageNet-normalised. Returns the outputs dict of SPEC §2.

        ``image_rows=(top, height)``: the inputs are rows ``top..top+H`` of images ``height``
        rows tall (a band of a tiled run; ``top`` a multiple of the stride), and take the
        position embedding those rows have in the whole image."""
        s = self.cfg.stride if stride is None else checked_stride(stride)
        self._check_inputs(left, right)
        n, _, h, w = left.shape
        top, height = self._check_image_rows(image_rows, h, s)
        unit = s * 2 ** (LEVELS - 1)  # pad so every level has whole pixels
        pad_h, pad_w = math.ceil(h / unit) * unit, math.ceil(w / unit) * unit
        valid_h, valid_w = math.ceil(h / s), math.ceil(w / s)

        x = torch.cat([left, right], dim=0)
        x = F.pad(x, (0, pad_w - w, 0, pad_h - h), mode="replicate")
        x = self.patch_embed(x, s)  # [2N, pad_h/s, pad_w/s, C]
        if self.ape is not None:
            x = x + self._ape(valid_h, valid_w, x.shape[1], x.shape[2], top // s, math.ceil(height / s))

        def cross_args(level):
            return s * 2**level, math.ceil(valid_w / 2**level)

        skips = {}
        for level, (stage, merge) in enumerate(zip(self.encoder, self.merges)):
            x = stage.rstb(x)
            if self.cfg.skip_position == "before_cross":
                skips[level] = x
            x = stage.cross(x, *cross_args(level))
            if self.cfg.skip_position == "after_cross":
                skips[level] = x
            x = merge(x)
        for stage in self.bottleneck:
            x = stage.cross(stage.rstb(x), *cross_args(LEVELS - 1))
        for level, expand, stage in zip(self.decoder_levels, self.expands, self.decoder):
            x = expand(x)
            if level in self.skip_levels:
                x = self.skip_fuse[str(level)](torch.cat([x, skips[level]], dim=-1))
            x = stage.rstb(x)
            if level > 0:
                x = stage.cross(x, *cross_args(level))
        cross = self.decoder[-1].cross  # Cross 7 gives the matching scores of the valid grid
        best = None
        if torch.is_grad_enabled():
            scores, plan = cross.matching_scores(x, s, valid_h, valid_w), None  # [N·h, w, w]
        else:  # the log plan will overwrite the scores: one [N·h, w+1, w+1] buffer, not two,
            # and the transport finds the rows' argmax as it writes them
            # Rows padded to 16 elements, so that the kernels' row starts stay 64-byte aligned
            # (vector loads and stores; w+1 columns alone would misalign every row).
            pitch = -(-(valid_w + 1) // 16) * 16
            plan = x.new_empty(n * valid_h, valid_w + 1, pitch, dtype=torch.promote_types(x.dtype, torch.float32))
            plan = plan[..., : valid_w + 1]
            cross.matching_scores(x, s, valid_h, valid_w, out=plan[:, :-1, :-1])
            best = torch.empty(n, valid_h, valid_w, dtype=torch.int64, device=x.device)
        with torch.autocast(device_type=left.device.type, enabled=False):  # transport in float32
            log_plan = (self.head.transport(scores) if plan is None
                        else self.head.transport_(plan, best.view(n * valid_h, valid_w)))
        scores = None  # the transport keeps only its plan: the scores need not live through the head
        return self.head(log_plan.view(n, valid_h, valid_w + 1, valid_w + 1), left, s, best)

    @torch.no_grad()
    def predict(self, left, right, stride: Optional[int] = None,
                image_rows: Optional[tuple[int, int]] = None, forward: Optional[Callable] = None) -> Prediction:
        """Disparity and occlusion for images in [0, 255] (numpy HWC, PIL, or tensors CHW/NCHW).

        A single pair gives [H, W] arrays; a batch gives [N, H, W]; ``image_rows`` as in
        :meth:`forward`; ``forward`` runs in place of the model's own (e.g. a
        :class:`~aauformer.graphs.CudaGraphForward` of it). Disparity is clamped at 0:
        the context adjustment can push it slightly negative, which no left-view match can be
        (``forward``'s ``disp`` stays unclamped so that the loss sees and corrects it).
        """
        device = next(self.parameters()).device
        left_t, single = to_batch(left, "left")
        right_t, _ = to_batch(right, "right")
        modes = {module: module.training for module in self.modules()}
        self.eval()
        try:
            out = (forward or self)(normalize(left_t.to(device)), normalize(right_t.to(device)), stride, image_rows)
        finally:
            for module, training in modes.items():
                module.training = training
        disp, occ = out["disp"].float().clamp_min(0).cpu().numpy(), out["occ"].float().cpu().numpy()
        return Prediction(disp[0], occ[0]) if single else Prediction(disp, occ)


def build_model(name: str = "base", **overrides) -> AAUformer:
    """``build_model("base"|"middle"|"large", **config_overrides)``."""
    return AAUformer(preset(name, **overrides))
