"""Procedural stereo pairs with exact disparity and occlusion.

A scene is a textured background whose disparity varies linearly with the image row (a
ground-plane-like slant) and elliptical fronto-parallel layers nearer to the camera. Every
layer is a horizontal shift per row, so both views, both disparity maps and both occlusion
masks are evaluated exactly (sub-pixel disparities included) from the continuous shapes.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class SyntheticConfig:
    height: int = 96
    width: int = 160
    min_disparity: float = 2.0
    max_disparity: float = 24.0
    layers: int = 3
    texture_octaves: int = 4


def _texture(rng: np.random.Generator, height: int, width: int, octaves: int) -> np.ndarray:
    """Multi-scale colour noise in [0, 255], float32 [H, W, 3]."""
    tex = np.zeros((height, width, 3), np.float32)
    for octave in range(octaves):
        cells = 2 ** (octave + 2)
        grid = rng.random((max(2, height // cells + 2), max(2, width // cells + 2), 3)).astype(np.float32)
        tex += cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC) / 2**octave
    tex -= tex.min()
    return tex * (255.0 / max(float(tex.max()), 1e-6))


@dataclass
class _Layer:
    texture: np.ndarray  # [H, W + pad, 3], indexed by left-view x
    base: float  # disparity at row 0
    slope: float  # disparity change per row
    ellipse: tuple | None  # (cx, cy, ax, ay) in left-view pixels; None = background

    def disparity(self, rows: np.ndarray) -> np.ndarray:
        return self.base + self.slope * rows

    def covers(self, x_left: np.ndarray, rows: np.ndarray) -> np.ndarray:
        if self.ellipse is None:
            return np.ones(np.broadcast(x_left, rows).shape, bool)
        cx, cy, ax, ay = self.ellipse
        return ((x_left - cx) / ax) ** 2 + ((rows - cy) / ay) ** 2 <= 1.0


def _scene(rng: np.random.Generator, cfg: SyntheticConfig) -> list[_Layer]:
    h, w = cfg.height, cfg.width
    pad = int(np.ceil(cfg.max_disparity)) + 2
    lo, hi = cfg.min_disparity, cfg.max_disparity
    split = lo + (hi - lo) * 0.4
    top, bottom = sorted(rng.uniform(lo, split, size=2))
    layers = [_Layer(_texture(rng, h, w + pad, cfg.texture_octaves), top, (bottom - top) / max(h - 1, 1), None)]
    for d in sorted(rng.uniform(split, hi, size=cfg.layers)):
        ellipse = (rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.1, 0.3) * w, rng.uniform(0.15, 0.4) * h)
        layers.append(_Layer(_texture(rng, h, w + pad, cfg.texture_octaves), float(d), 0.0, ellipse))
    return layers  # far to near


def _sample(texture: np.ndarray, x: np.ndarray, rows: np.ndarray) -> np.ndarray:
    map_x = np.ascontiguousarray(np.broadcast_to(x, np.broadcast(x, rows).shape), np.float32)
    map_y = np.ascontiguousarray(np.broadcast_to(rows, map_x.shape), np.float32)
    return cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def synthetic_pair(cfg: SyntheticConfig | None = None, seed: int = 0) -> dict:
    """One rectified pair: ``left``/``right`` uint8 [H, W, 3], ``disp_left``/``disp_right``
    float32 [H, W] (pixels, positive), ``occ_left``/``occ_right`` bool [H, W]."""
    cfg = cfg or SyntheticConfig()
    if cfg.min_disparity < 0 or cfg.max_disparity <= cfg.min_disparity:
        raise ValueError(f"need 0 <= min_disparity < max_disparity, got {cfg.min_disparity}, {cfg.max_disparity}")
    rng = np.random.default_rng(seed)
    layers = _scene(rng, cfg)
    h, w = cfg.height, cfg.width
    rows = np.arange(h, dtype=np.float64)[:, None]
    x = np.arange(w, dtype=np.float64)[None, :]

    views = {}
    for view, sign in (("left", 0.0), ("right", 1.0)):
        image = np.zeros((h, w, 3), np.float32)
        disp = np.zeros((h, w), np.float32)
        owner = np.zeros((h, w), np.int64)
        for index, layer in enumerate(layers):
            d = layer.disparity(rows)
            x_left = x + sign * d  # right-view pixel x shows the left-view point x + d
            covered = layer.covers(x_left, rows)
            image[covered] = _sample(layer.texture, x_left, rows)[covered]
            disp[covered] = np.broadcast_to(d, covered.shape)[covered]
            owner[covered] = index
        views[view] = (image, disp, owner)

    def occluded(owner: np.ndarray, view: str) -> np.ndarray:
        """A point is occluded if it leaves the other view or a nearer layer covers it there."""
        occ = np.zeros((h, w), bool)
        for index, layer in enumerate(layers):
            d = layer.disparity(rows)
            other = x - d if view == "left" else x + d  # its position in the other view
            hidden = (other < 0) | (other > w - 1)
            for nearer in layers[index + 1:]:
                # covers() takes left-view coordinates; a right-view position x_r shows x_r + d'
                hidden |= nearer.covers(other + nearer.disparity(rows) if view == "left" else other, rows)
            occ |= (owner == index) & hidden
        return occ

    left, disp_left, owner_left = views["left"]
    right, disp_right, owner_right = views["right"]
    return {
        "left": np.clip(left + 0.5, 0, 255).astype(np.uint8),
        "right": np.clip(right + 0.5, 0, 255).astype(np.uint8),
        "disp_left": disp_left,
        "disp_right": disp_right,
        "occ_left": occluded(owner_left, "left"),
        "occ_right": occluded(owner_right, "right"),
    }
