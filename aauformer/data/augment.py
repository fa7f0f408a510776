"""Training augmentations in the manner of STTR: a mirrored view swap where the right view's
ground truth exists, random crop, colour changes applied to both views or (with some
probability) to each view separately, and a small vertical shift and rotation of the right
image only (imperfect rectification).

A transform takes a sample (``left``/``right`` float32 [H, W, 3] in [0, 255], ``disp`` float32
[H, W], ``valid``/``occ`` bool [H, W]) and a ``numpy.random.Generator`` and returns the new
sample; all randomness comes from that generator, so a sample is reproducible from its seed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np
import torch

from ..loss import occlusion_from_disparity


def mark_out_of_frame(sample: dict) -> dict:
    """Left pixels whose match x − d lies left of the right image are occluded."""
    x = np.arange(sample["disp"].shape[1], dtype=np.float32)[None, :]
    sample["occ"] = sample["occ"] | (sample["valid"] & (x - sample["disp"] < 0))
    return sample


class Compose:
    def __init__(self, *transforms):
        self.transforms = transforms
        self.needs_right_view = any(getattr(t, "needs_right_view", False) for t in transforms)

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        for transform in self.transforms:
            sample = transform(sample, rng)
        return sample


def _mirror(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array[:, ::-1])


@dataclass
class ViewSwap:
    """With probability ``prob``, mirror both views and swap them (STTR's flip): the mirrored
    right view is the new left one, its ground truth the right view's (``disp_right``, and
    ``occ_right`` or else the occlusion derived from both disparities). Samples without
    right-view ground truth pass unchanged. Put it first: it consumes the right-view keys."""

    prob: float = 0.5
    needs_right_view: ClassVar[bool] = True

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        sample = dict(sample)
        disp_right, occ_right = sample.pop("disp_right", None), sample.pop("occ_right", None)
        if disp_right is None or rng.random() >= self.prob:
            return sample
        disp, disp_other = _mirror(disp_right), _mirror(sample["disp"])
        valid = np.isfinite(disp) & (disp > 0)
        if occ_right is None:
            occ = occlusion_from_disparity(torch.from_numpy(disp), torch.from_numpy(disp_other)).numpy()
        else:
            occ = _mirror(occ_right)
        swapped = {**sample, "left": _mirror(sample["right"]), "right": _mirror(sample["left"]),
                   "disp": np.where(valid, disp, 0).astype(np.float32), "valid": valid, "occ": valid & occ}
        return mark_out_of_frame(swapped)


@dataclass
class RandomCrop:
    """The same window of both views at a random position. Smaller images are padded at the
    bottom/right (black, no ground truth). Occlusion at the new left border is added."""

    height: int
    width: int

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        h, w = sample["disp"].shape
        pad_h, pad_w = max(self.height - h, 0), max(self.width - w, 0)
        if pad_h or pad_w:
            sample = {k: np.pad(v, [(0, pad_h), (0, pad_w)] + [(0, 0)] * (v.ndim - 2)) if isinstance(v, np.ndarray)
                      else v for k, v in sample.items()}
            h, w = h + pad_h, w + pad_w
        top, left = int(rng.integers(0, h - self.height + 1)), int(rng.integers(0, w - self.width + 1))
        window = (slice(top, top + self.height), slice(left, left + self.width))
        sample = {k: np.ascontiguousarray(v[window]) if isinstance(v, np.ndarray) else v for k, v in sample.items()}
        return mark_out_of_frame(sample)


@dataclass
class ColorJitter:
    """Brightness (× 1±b), contrast (around the mean, × 1±c), saturation (× 1±s), gamma
    (in [1/g, g]), per-channel shift (±shift) and Gaussian noise (std up to ``noise``). With
    probability ``asymmetric`` the right view draws its own parameters, otherwise both views
    get the same."""

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    gamma: float = 1.2
    shift: float = 10.0
    noise: float = 3.0
    asymmetric: float = 0.2

    def _draw(self, rng: np.random.Generator) -> dict:
        return {
            "brightness": rng.uniform(1 - self.brightness, 1 + self.brightness),
            "contrast": rng.uniform(1 - self.contrast, 1 + self.contrast),
            "saturation": rng.uniform(1 - self.saturation, 1 + self.saturation),
            "gamma": np.exp(rng.uniform(-np.log(self.gamma), np.log(self.gamma))),
            "shift": rng.uniform(-self.shift, self.shift, size=3),
            "noise": rng.uniform(0, self.noise),
        }

    @staticmethod
    def _apply(image: np.ndarray, p: dict, rng: np.random.Generator) -> np.ndarray:
        x = image * p["brightness"]
        x = (x - x.mean()) * p["contrast"] + x.mean()
        gray = x.mean(axis=2, keepdims=True)
        x = (x - gray) * p["saturation"] + gray
        x = 255.0 * (np.clip(x, 0, 255) / 255.0) ** p["gamma"] + p["shift"]
        x = x + rng.normal(0, p["noise"], size=x.shape)
        return np.clip(x, 0, 255).astype(np.float32)

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        left_params = self._draw(rng)
        right_params = self._draw(rng) if rng.random() < self.asymmetric else left_params
        return {**sample, "left": self._apply(sample["left"], left_params, rng),
                "right": self._apply(sample["right"], right_params, rng)}


@dataclass
class RightImageJitter:
    """With probability ``prob``, shift the right image vertically by up to ±``max_shift`` px
    and rotate it by up to ±``max_rotation`` degrees about its centre. The left view and its
    ground truth are unchanged: the model must tolerate slightly imperfect rectification."""

    max_shift: float = 1.5
    max_rotation: float = 0.2
    prob: float = 0.5

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        if rng.random() >= self.prob:
            return sample
        h, w = sample["right"].shape[:2]
        matrix = cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-self.max_rotation, self.max_rotation), 1.0)
        matrix[1, 2] += rng.uniform(-self.max_shift, self.max_shift)
        right = cv2.warpAffine(sample["right"], matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return {**sample, "right": right}


def sttr_augmentation(crop_height: int, crop_width: int) -> Compose:
    """View swap, random crop, right-image jitter, then colour changes (the order STTR uses)."""
    return Compose(ViewSwap(), RandomCrop(crop_height, crop_width), RightImageJitter(), ColorJitter())
