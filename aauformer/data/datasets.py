"""Stereo data sets as torch ``Dataset``s over the public on-disk layouts.

Every data set returns the same sample: ``left``/``right`` float32 [3, H, W] in [0, 255]
(normalise with ``aauformer.imaging.normalize``), ``disp`` float32 [H, W] in left-view pixels
(0 where there is no ground truth), ``valid`` bool [H, W] (ground truth present), ``occ`` bool
[H, W] (left pixels without a match in the right view) and ``name``. Occlusion comes from the
data set where it ships one (FlyingThings3D subset, Middlebury/ETH3D ``mask0nocc``, KITTI
occ-minus-noc, Sintel, SCARED), else it is derived from the left (and right, where present)
disparity; in all cases pixels whose match falls left of the right image are occluded.

An item is an index or ``(index, seed)``: the seed drives the ``transform``'s random numbers,
so a training stream is reproducible whatever the number of loader workers.
"""
from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..io import IMAGE_EXTENSIONS, KITTI_SCALE, read_disparity, read_sintel_disparity, read_stereo_pair
from ..io.disparity import DISPARITY_EXTENSIONS
from ..loss import occlusion_from_disparity
from .augment import mark_out_of_frame
from .synthetic import SyntheticConfig, synthetic_pair

PathLike = Union[str, os.PathLike]
Transform = Callable[[dict, np.random.Generator], dict]


@dataclass
class PairFiles:
    """The files of one sample. At most one of the occlusion sources is set: ``occ`` (a mask
    image, nonzero = occluded, or several whose union is, e.g. Sintel's ``occlusions`` and
    ``outofframe``), ``nocc_mask`` (Middlebury/ETH3D ``mask0nocc``: 255 = not occluded;
    Middlebury marks occluded pixels 128 and those without ground truth 0) or ``noc_disp``
    (KITTI: a pixel with ground truth in ``disp`` but not in ``noc_disp`` is occluded)."""

    left: Path
    right: Path
    name: str
    disp: Optional[Path] = None
    disp_right: Optional[Path] = None
    occ: Union[Path, Sequence[Path], None] = None
    occ_right: Optional[Path] = None  # the right view's own occlusion mask (nonzero = occluded)
    nocc_mask: Optional[Path] = None
    noc_disp: Optional[Path] = None


def _to_tensors(sample: dict) -> dict:
    def image(x):
        return torch.from_numpy(np.ascontiguousarray(x, np.float32)).permute(2, 0, 1).contiguous()

    return {
        "left": image(sample["left"]),
        "right": image(sample["right"]),
        "disp": torch.from_numpy(np.ascontiguousarray(sample["disp"], np.float32)),
        "valid": torch.from_numpy(np.ascontiguousarray(sample["valid"], bool)),
        "occ": torch.from_numpy(np.ascontiguousarray(sample["occ"], bool)),
        "name": sample["name"],
    }


class StereoDataset(Dataset):
    """Base class: subclasses implement ``__len__`` and ``load(index)`` (a numpy sample)."""

    def __init__(self, transform: Optional[Transform] = None):
        self.transform = transform

    def load(self, index: int, right_view: bool = False) -> dict:
        """Sample ``index``, untransformed; ``right_view`` adds the right view's ground truth where
        the set has it (``disp_right`` as read, and ``occ_right`` where the set ships one)."""
        raise NotImplementedError

    @property
    def right_view(self) -> bool:
        """Whether the transform uses the right view's ground truth (:class:`ViewSwap`)."""
        return bool(getattr(self.transform, "needs_right_view", False))

    def __getitem__(self, item) -> dict:
        index, seed = item if isinstance(item, tuple) else (item, None)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {type(self).__name__} of {len(self)} samples")
        sample = self.load(index, self.right_view)
        if self.transform is not None:
            sample = self.transform(sample, np.random.default_rng(seed))
        return _to_tensors(sample)


class StereoSubset(StereoDataset):
    """The samples ``indices`` of ``base`` (their untransformed loads), under its own ``transform``
    (which alone decides whether the right view's ground truth is read)."""

    def __init__(self, base: StereoDataset, indices: Sequence[int], transform: Optional[Transform] = None):
        super().__init__(transform)
        self.base, self.indices = base, [int(i) for i in indices]

    def __len__(self) -> int:
        return len(self.indices)

    def load(self, index: int, right_view: bool = False) -> dict:
        return self.base.load(self.indices[index], right_view)


def pairs_with_ground_truth(dataset: StereoDataset, count: Optional[int] = None) -> Optional[int]:
    """How many of the first ``count`` samples (default all) have ground truth: a disparity
    file, or synthetic pairs' exact disparity; None for a set of another kind."""
    flags = _ground_truth_flags(dataset)
    return None if flags is None else sum(flags[:count])


def _ground_truth_flags(dataset: StereoDataset) -> Optional[list[bool]]:
    if isinstance(dataset, StereoSubset):
        base = _ground_truth_flags(dataset.base)
        return None if base is None else [base[i] for i in dataset.indices]
    if isinstance(dataset, StereoConcat):
        parts = [_ground_truth_flags(part) for part in dataset.parts]
        return None if None in parts else [flag for part in parts for flag in part]
    if isinstance(dataset, FileStereoDataset):
        return [pair.disp is not None for pair in dataset.pairs]
    if isinstance(dataset, SyntheticStereo):
        return [True] * len(dataset)
    return None


def holdout_indices(size: int, count: int, seed: int) -> tuple[list[int], list[int]]:
    """(kept, held out): ``count`` of ``range(size)`` drawn with ``seed``, both sorted."""
    if not 0 < count < size:
        raise ValueError(f"cannot hold out {count} of {size} samples (need 0 < count < {size})")
    held = set(np.random.default_rng([seed, size]).permutation(size)[:count].tolist())
    return [i for i in range(size) if i not in held], sorted(held)


class FileStereoDataset(StereoDataset):
    """A data set of :class:`PairFiles`; 16-bit PNG disparities are divided by ``png_scale``.
    An ``occ`` mask marks occlusion with any nonzero value, or only with ``occ_value`` where a
    subclass sets one (SCARED: 128)."""

    occ_value: Optional[int] = None

    def __init__(self, pairs: Sequence[PairFiles], transform: Optional[Transform] = None,
                 png_scale: float = KITTI_SCALE, description: str = ""):
        super().__init__(transform)
        if not pairs:
            raise ValueError(f"{type(self).__name__}: no samples found {description}".rstrip())
        self.pairs = list(pairs)
        self.png_scale = png_scale

    def __len__(self) -> int:
        return len(self.pairs)

    def read_disparity(self, path: Path) -> np.ndarray:
        return read_disparity(path, self.png_scale)

    def load(self, index: int, right_view: bool = False) -> dict:
        pair = self.pairs[index]
        left, right = read_stereo_pair(pair.left, pair.right)
        shape = left.shape[:2]
        if pair.disp is None:
            disp = np.zeros(shape, np.float32)
        else:
            disp = self._checked(self.read_disparity(pair.disp), shape, pair.disp)
        valid = np.isfinite(disp) & (disp > 0)
        right_disp = None
        if pair.disp_right is not None and (right_view or not (pair.nocc_mask or pair.occ or pair.noc_disp)):
            right_disp = self._checked(self.read_disparity(pair.disp_right), shape, pair.disp_right)
        if pair.nocc_mask is not None:
            # As the benchmarks' own evaluators: every finite GT pixel counts, only 255 is matched.
            occ = valid & (self._checked(_read_mask(pair.nocc_mask), shape, pair.nocc_mask) != 255)
        elif pair.occ is not None:
            masks = [pair.occ] if isinstance(pair.occ, Path) else pair.occ
            occ = valid & np.logical_or.reduce([self._occluded(self._checked(_read_mask(m), shape, m)) for m in masks])
        elif pair.noc_disp is not None:
            noc = self._checked(self.read_disparity(pair.noc_disp), shape, pair.noc_disp)
            occ = valid & ~(np.isfinite(noc) & (noc > 0))
        else:
            disp_right = None if right_disp is None else torch.from_numpy(right_disp)
            occ = occlusion_from_disparity(torch.from_numpy(disp), disp_right).numpy()
        sample = {"left": left.astype(np.float32), "right": right.astype(np.float32),
                  "disp": np.where(valid, disp, 0).astype(np.float32), "valid": valid, "occ": occ, "name": pair.name}
        if right_view and right_disp is not None:
            sample["disp_right"] = right_disp
            if pair.occ_right is not None:
                sample["occ_right"] = self._checked(_read_mask(pair.occ_right), shape, pair.occ_right) > 0
        return mark_out_of_frame(sample)

    def _occluded(self, mask: np.ndarray) -> np.ndarray:
        return mask > 0 if self.occ_value is None else mask == self.occ_value

    @staticmethod
    def _checked(array: np.ndarray, shape: tuple, path: Path) -> np.ndarray:
        if array.shape[:2] != shape:
            raise ValueError(f"{path} is {array.shape[1]}x{array.shape[0]} but its images are {shape[1]}x{shape[0]}")
        return array


def _read_mask(path: Path) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise ValueError(f"{path} is not a readable mask image")
    return mask


def _sorted_glob(pattern: str) -> list[Path]:
    return sorted(Path(p) for p in glob.glob(pattern, recursive=True))


def _existing(path: Path) -> Optional[Path]:
    return path if path.is_file() else None


class SceneFlowFrames(FileStereoDataset):
    """A SceneFlow part (FlyingThings3D, Monkaa, Driving): ``frames_{cleanpass,finalpass}/
    [split/]<path>/{left,right}/NNNN.png`` and ``disparity/[split/]<path>/{left,right}/NNNN.pfm``
    (960×540), any ``<path>`` depth. Occlusion from the left/right disparity check (the full
    sets ship none; see :class:`FlyingThings3DSubset`)."""

    def __init__(self, root: PathLike, split: Optional[str] = None, image_pass: str = "clean",
                 transform: Optional[Transform] = None):
        root, sub = Path(root), Path(split or "")
        frames = root / f"frames_{image_pass}pass" / sub
        pairs = []
        for left in _sorted_glob(str(frames / "**" / "left" / "*.png")):
            scene = left.parent.parent.relative_to(frames)
            disp_dir = root / "disparity" / sub / scene
            pairs.append(PairFiles(left, left.parent.parent / "right" / left.name, "_".join([*scene.parts, left.stem]),
                                   disp_dir / "left" / f"{left.stem}.pfm",
                                   _existing(disp_dir / "right" / f"{left.stem}.pfm")))
        super().__init__(pairs, transform, description=f"under {frames}")

    def read_disparity(self, path: Path) -> np.ndarray:
        return np.abs(super().read_disparity(path))  # as torchvision does: a guard against signed maps


class FlyingThings3D(SceneFlowFrames):
    """SceneFlow FlyingThings3D: ``frames_*pass/{TRAIN,TEST}/{A,B,C}/NNNN/{left,right}/*.png``."""

    def __init__(self, root: PathLike, split: str = "TRAIN", image_pass: str = "clean",
                 transform: Optional[Transform] = None):
        super().__init__(root, split.upper(), image_pass, transform)


class StereoConcat(StereoDataset):
    """The samples of ``parts`` one after another (their untransformed loads), under ``transform``;
    ``prefixes`` (one per part) keep sample names apart where the parts' names repeat."""

    def __init__(self, parts: Sequence[StereoDataset], transform: Optional[Transform] = None,
                 prefixes: Optional[Sequence[str]] = None):
        super().__init__(transform)
        self.parts = list(parts)
        self.prefixes = list(prefixes) if prefixes is not None else [""] * len(self.parts)
        if len(self.prefixes) != len(self.parts):
            raise ValueError(f"{len(self.prefixes)} name prefixes for {len(self.parts)} parts")
        self.pairs = [pair for part in self.parts for pair in getattr(part, "pairs", ())]
        self._ends = np.cumsum([len(part) for part in self.parts])

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def load(self, index: int, right_view: bool = False) -> dict:
        part = int(np.searchsorted(self._ends, index, side="right"))
        start = int(self._ends[part - 1]) if part else 0
        sample = self.parts[part].load(index - start, right_view)
        sample["name"] = self.prefixes[part] + sample["name"]
        return sample


def _sceneflow(root: Path, split: str, image_pass: str = "clean", transform: Optional[Transform] = None):
    """``root/{FlyingThings3D,Monkaa,Driving}`` (torchvision's layout): TRAIN is all three,
    TEST FlyingThings3D's test split (the others have none)."""
    parts = [FlyingThings3D(root / "FlyingThings3D", split, image_pass)]
    if split.upper() == "TRAIN":
        parts += [SceneFlowFrames(root / name, None, image_pass) for name in ("Monkaa", "Driving")]
    return StereoConcat(parts, transform)


class FlyingThings3DSubset(FileStereoDataset):
    """The FlyingThings3D subset with occlusion (DispNet/FlowNet2 release):
    ``{train,val}/image_{clean,final}/{left,right}/NNNNNNN.png``, ``disparity/{left,right}/*.pfm``,
    ``disparity_occlusions/{left,right}/*.png`` (white = occluded)."""

    def __init__(self, root: PathLike, split: str = "train", image_pass: str = "clean",
                 transform: Optional[Transform] = None):
        base = Path(root) / split.lower()
        images = base / f"image_{image_pass}"
        disparity, occlusion = base / "disparity", base / "disparity_occlusions"
        pairs = [PairFiles(left, images / "right" / left.name, left.stem, disparity / "left" / f"{left.stem}.pfm",
                           _existing(disparity / "right" / f"{left.stem}.pfm"),
                           occlusion / "left" / f"{left.stem}.png", _existing(occlusion / "right" / f"{left.stem}.png"))
                 for left in _sorted_glob(str(images / "left" / "*.png"))]
        super().__init__(pairs, transform, description=f"under {images}")

    def read_disparity(self, path: Path) -> np.ndarray:
        return np.abs(super().read_disparity(path))


class _Kitti(FileStereoDataset):
    left_dir = right_dir = occ_dir = noc_dir = ""

    def __init__(self, root: PathLike, split: str = "training", transform: Optional[Transform] = None):
        base = Path(root) / split
        pairs = []
        for left in _sorted_glob(str(base / self.left_dir / "*_10.png")):
            disp = _existing(base / self.occ_dir / left.name)
            pairs.append(PairFiles(left, base / self.right_dir / left.name, left.stem, disp,
                                   noc_disp=_existing(base / self.noc_dir / left.name) if disp else None))
        super().__init__(pairs, transform, description=f"under {base / self.left_dir}")


class Kitti2015(_Kitti):
    """KITTI 2015: ``{training,testing}/image_2`` (left), ``image_3`` (right), ``disp_occ_0``
    and ``disp_noc_0`` (16-bit PNG, d = v/256, 0 = none). Ground truth is ``disp_occ_0``;
    occluded = in ``disp_occ_0`` but not in ``disp_noc_0``."""

    left_dir, right_dir, occ_dir, noc_dir = "image_2", "image_3", "disp_occ_0", "disp_noc_0"


class Kitti2012(_Kitti):
    """KITTI 2012: ``colored_0``/``colored_1``, ``disp_occ``/``disp_noc`` (same encoding)."""

    left_dir, right_dir, occ_dir, noc_dir = "colored_0", "colored_1", "disp_occ", "disp_noc"


def _kitti(root: Path, split: str, transform: Optional[Transform] = None):
    """``root/KITTI2012`` and ``root/KITTI2015`` together (394 training pairs: the paper's KITTI
    fine-tuning set); names carry the year, ``kitti12_000000_10``, as both use the same ones."""
    parts = [Kitti2012(root / "KITTI2012", split), Kitti2015(root / "KITTI2015", split)]
    return StereoConcat(parts, transform, prefixes=("kitti12_", "kitti15_"))


class Sintel(FileStereoDataset):
    """MPI Sintel stereo: ``training/{clean,final}_{left,right}/<scene>/frame_NNNN.png``,
    ``disparities/`` (RGB-encoded, :func:`~aauformer.io.read_sintel_disparity`), ``occlusions/``
    (white = occluded in the right view) and ``outofframe/`` (white = leaves the right frame);
    occluded = either."""

    def __init__(self, root: PathLike, split: str = "training", image_pass: str = "final",
                 transform: Optional[Transform] = None):
        base = Path(root) / split
        images = base / f"{image_pass}_left"
        pairs = []
        for left in _sorted_glob(str(images / "*" / "*.png")):
            scene = left.parent.name
            disp = _existing(base / "disparities" / scene / left.name)
            masks = [m for m in (base / "occlusions" / scene / left.name, base / "outofframe" / scene / left.name)
                     if disp and m.is_file()]
            pairs.append(PairFiles(left, base / f"{image_pass}_right" / scene / left.name, f"{scene}_{left.stem}",
                                   disp, occ=masks or None))
        super().__init__(pairs, transform, description=f"under {images}")

    def read_disparity(self, path: Path) -> np.ndarray:
        return read_sintel_disparity(path)


def _scene_pairs(scenes: Sequence[Path], gt_root: Callable[[Path], Path], left: str = "im0.png",
                 right: str = "im1.png") -> list[PairFiles]:
    """Middlebury/ETH3D scene folders: ``im0.png``, ``im1.png``, ``disp0GT.pfm`` and
    ``mask0nocc.png`` (in ``gt_root(scene)``)."""
    pairs = []
    for scene in scenes:
        gt = gt_root(scene)
        disp = _existing(gt / "disp0GT.pfm")
        pairs.append(PairFiles(scene / left, scene / right, scene.name, disp,
                               nocc_mask=_existing(gt / "mask0nocc.png") if disp else None))
    return pairs


def _scenes(base: Path) -> list[Path]:
    return sorted(p for p in base.glob("*") if (p / "im0.png").is_file())


class MiddEval3(FileStereoDataset):
    """Middlebury MiddEval3: ``{training,test}{Q,H,F}/<Scene>/im0.png, im1.png, calib.txt`` with
    the GT archive's ``disp0GT.pfm`` (``inf`` = none) and ``mask0nocc.png`` in the same folders."""

    def __init__(self, root: PathLike, split: str = "training", resolution: str = "Q",
                 transform: Optional[Transform] = None):
        if resolution not in ("Q", "H", "F"):
            raise ValueError(f"resolution must be Q, H or F, got {resolution!r}")
        base = Path(root) / f"{split}{resolution}"
        super().__init__(_scene_pairs(_scenes(base), lambda scene: scene), transform, description=f"under {base}")


class Middlebury2014(FileStereoDataset):
    """Middlebury 2014 full-size scenes: ``<Scene>-{perfect,imperfect}/im0.png, im1.png
    (or im1E/im1L), disp0.pfm, disp1.pfm, calib.txt``; occlusion from the disp0/disp1 check."""

    def __init__(self, root: PathLike, calibration: str = "perfect", right_image: str = "im1.png",
                 transform: Optional[Transform] = None):
        scenes = sorted(p for p in Path(root).glob(f"*-{calibration}") if (p / "im0.png").is_file())
        pairs = [PairFiles(s / "im0.png", s / right_image, s.name, s / "disp0.pfm", _existing(s / "disp1.pfm"))
                 for s in scenes]
        super().__init__(pairs, transform, description=f"matching {Path(root) / f'*-{calibration}'}")


class ETH3D(FileStereoDataset):
    """ETH3D two-view: ``two_view_{training,test}/<scene>/im0.png, im1.png, calib.txt`` (gray
    images stored as PNG) and ``two_view_training_gt/<scene>/disp0GT.pfm, mask0nocc.png``."""

    def __init__(self, root: PathLike, split: str = "training", transform: Optional[Transform] = None):
        root = Path(root)
        base = root / f"two_view_{split}"
        pairs = _scene_pairs(_scenes(base), lambda scene: root / f"two_view_{split}_gt" / scene.name)
        super().__init__(pairs, transform, description=f"under {base}")


def _natural_key(name: str) -> tuple:
    """Sort key comparing runs of digits as numbers (``frame2`` before ``frame10``), as STTR's
    ``natsorted`` does."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name))


def _files_by_stem(folder: Path, extensions: Sequence[str]) -> dict[str, Path]:
    """The files of ``folder`` with one of ``extensions``, by name without extension."""
    files: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.is_file() and path.suffix.lower() in extensions:
            if path.stem in files:
                raise ValueError(f"{folder} holds both {files[path.stem].name} and {path.name}: which one is meant?")
            files[path.stem] = path
    return files


def _name_list(names: Sequence[str], limit: int = 3) -> str:
    shown = ", ".join(sorted(names, key=_natural_key)[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


class Scared(FileStereoDataset):
    """SCARED (the MICCAI 2019 endoscopic stereo challenge) as STTR prepared it:
    ``{train,test}/left/*.png``, ``right/``, ``disparity/`` (float ``.tiff`` in STTR's release;
    ``.pfm`` and the other disparity formats also read; the left view's ground truth, occluded
    pixels included), ``occlusion/*.png`` (occluded where the value is 128, as STTR reads it).
    The folder names ``img_left``, ``img_right``, ``disp_left`` and ``occ_left`` are read as
    well, and ``root`` may itself be a split folder. Files pair by name (extension aside), in
    natural order (``2`` before ``10``, as STTR's ``natsorted``); every folder present must hold
    exactly the left images' names. Without ``disparity/`` the pairs have no ground truth,
    without ``occlusion/`` occlusion is derived from the disparity. STTR's release holds
    ``train/`` only, and STTR scores SCARED on it (its ``validation`` split reads ``train/``),
    so ``train`` is also the default evaluation split; ``test`` names the challenge's test sets."""

    LAYOUTS = (("left", "right", "disparity", "occlusion"), ("img_left", "img_right", "disp_left", "occ_left"))
    occ_value = 128

    def __init__(self, root: PathLike, split: str = "train", transform: Optional[Transform] = None):
        root = Path(root)
        base = root / split
        if not base.is_dir() and any((root / layout[0]).is_dir() for layout in self.LAYOUTS):
            base = root  # the split folder itself
        found = [layout for layout in self.LAYOUTS if (base / layout[0]).is_dir()]
        if len(found) > 1:
            raise ValueError(f"{base} holds both {found[0][0]}/ and {found[1][0]}/: keep one SCARED layout")
        if not found:
            raise ValueError(f"{type(self).__name__}: no samples found under {base} (no left/ or img_left/ folder)")
        left_dir, right_dir, disp_dir, occ_dir = (base / name for name in found[0])
        lefts = _files_by_stem(left_dir, IMAGE_EXTENSIONS)
        rights = self._paired(lefts, left_dir, right_dir, IMAGE_EXTENSIONS, required=True)
        disps = self._paired(lefts, left_dir, disp_dir, DISPARITY_EXTENSIONS)
        masks = self._paired(lefts, left_dir, occ_dir, IMAGE_EXTENSIONS) if disps else {}  # no GT: nothing to mask
        pairs = [PairFiles(lefts[stem], rights[stem], stem, disps.get(stem), occ=masks.get(stem))
                 for stem in sorted(lefts, key=_natural_key)]
        super().__init__(pairs, transform, description=f"in {left_dir}")

    @staticmethod
    def _paired(lefts: dict, left_dir: Path, folder: Path, extensions: Sequence[str], required: bool = False) -> dict:
        """``folder``'s files by stem, which must be exactly the left images' stems; {} where an
        optional folder is absent."""
        if not folder.is_dir():
            if required and lefts:
                raise ValueError(f"{folder} does not exist: {left_dir} holds {len(lefts)} left images "
                                 "without right ones")
            return {}
        files = _files_by_stem(folder, extensions)
        missing, extra = set(lefts) - set(files), set(files) - set(lefts)
        if missing or extra:
            problems = []
            if missing:
                problems.append(f"{len(missing)} of {len(lefts)} left images have no file in {folder.name}/ "
                                f"({_name_list(missing)})")
            if extra:
                problems.append(f"{len(extra)} files of {folder.name}/ have no left image ({_name_list(extra)})")
            raise ValueError(f"SCARED files under {folder.parent} do not pair up: " + "; ".join(problems))
        return files


def expand_paths(spec: Union[PathLike, Sequence[PathLike]], extensions: Sequence[str] = IMAGE_EXTENSIONS) -> list[Path]:
    """Files named by ``spec``: a file, a folder (its files with ``extensions``, sorted), a glob
    pattern (sorted matches), or a list of those."""
    if isinstance(spec, (list, tuple)):
        return [p for item in spec for p in expand_paths(item, extensions)]
    path = Path(spec)
    if path.is_dir():
        return sorted(p for p in path.iterdir() if p.suffix.lower() in extensions and p.is_file())
    if glob.has_magic(str(spec)) and not path.is_file():  # a real file named "left[1].png" is itself
        return _sorted_glob(str(spec))
    return [path]


class FolderStereo(FileStereoDataset):
    """Your own data: ``left``/``right`` (and optional ``disparity``, ``disparity_right``,
    ``occlusion``) are folders, globs or lists of files, paired in sorted order. Disparity
    files may be ``.pfm``, 16-bit ``.png`` (value / ``png_scale``), float or 16-bit ``.tiff``,
    ``.npy`` or ``.npz``; an occlusion image is nonzero where occluded."""

    def __init__(self, left, right, disparity=None, occlusion=None, disparity_right=None,
                 transform: Optional[Transform] = None, png_scale: float = KITTI_SCALE):
        lefts = expand_paths(left)
        columns = {"right": expand_paths(right)}
        for key, spec, ext in (("disparity", disparity, DISPARITY_EXTENSIONS), ("occlusion", occlusion, IMAGE_EXTENSIONS),
                               ("disparity_right", disparity_right, DISPARITY_EXTENSIONS)):
            columns[key] = [None] * len(lefts) if spec is None else expand_paths(spec, ext)
        for key, files in columns.items():
            if len(files) != len(lefts):
                raise ValueError(f"{len(lefts)} left images but {len(files)} {key} files")
        pairs = [PairFiles(l, r, l.stem, disp=d, disp_right=dr, occ=o) for l, r, d, o, dr in
                 zip(lefts, columns["right"], columns["disparity"], columns["occlusion"], columns["disparity_right"])]
        super().__init__(pairs, transform, png_scale, description=f"for {left}")

    @classmethod
    def from_list(cls, list_file: PathLike, root: Optional[PathLike] = None, **kwargs) -> "FolderStereo":
        """A text file of ``left right [disparity [occlusion]]`` per line (paths relative to
        ``root``, default the list's folder; ``-`` for a missing column; ``#`` comments)."""
        list_file = Path(list_file)
        root = Path(root) if root is not None else list_file.parent
        rows = [line.split() for line in list_file.read_text().splitlines() if line.strip() and not line.startswith("#")]
        bad = [i + 1 for i, row in enumerate(rows) if not 2 <= len(row) <= 4]
        if bad:
            raise ValueError(f"{list_file}: lines {bad} do not have 2 to 4 columns (left right [disparity [occlusion]])")

        def column(k):
            values = [row[k] if len(row) > k and row[k] != "-" else None for row in rows]
            if all(v is None for v in values):
                return None
            if any(v is None for v in values):
                raise ValueError(f"{list_file}: column {k + 1} is given for some lines only")
            return [root / v for v in values]

        return cls(column(0), column(1), column(2), column(3), **kwargs)


class SyntheticStereo(StereoDataset):
    """``length`` procedural pairs (:func:`synthetic_pair` with seeds ``seed + index``): exact
    disparity everywhere and exact occlusion; no files needed."""

    def __init__(self, length: int = 1000, config: Optional[SyntheticConfig] = None, seed: int = 0,
                 transform: Optional[Transform] = None):
        super().__init__(transform)
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        self.length, self.config, self.seed = length, config or SyntheticConfig(), seed

    def __len__(self) -> int:
        return self.length

    def load(self, index: int, right_view: bool = False) -> dict:
        pair = synthetic_pair(self.config, seed=self.seed + index)
        sample = {"left": pair["left"].astype(np.float32), "right": pair["right"].astype(np.float32),
                  "disp": pair["disp_left"], "valid": np.ones(pair["disp_left"].shape, bool),
                  "occ": pair["occ_left"], "name": f"synthetic_{self.seed + index:06d}"}
        if right_view:
            sample |= {"disp_right": pair["disp_right"], "occ_right": pair["occ_right"]}
        return sample


EVAL_SEED_OFFSET = 1_000_000  # synthetic evaluation pairs never coincide with training pairs


def _folder(root: Path, split: Optional[str], transform: Optional[Transform] = None):
    if root.is_file():
        return FolderStereo.from_list(root, transform=transform)
    sub = root / split if split else root

    def optional(name):
        return sub / name if (sub / name).is_dir() else None

    return FolderStereo(sub / "left", sub / "right", optional("disparity"), optional("occlusion"),
                        optional("disparity_right"), transform=transform)


# name -> (builder(root, split, transform=...), default training split, default evaluation split)
DATASETS = {
    "things": (FlyingThings3D, "TRAIN", "TEST"),
    "things_final": (partial(FlyingThings3D, image_pass="final"), "TRAIN", "TEST"),
    "sceneflow": (_sceneflow, "TRAIN", "TEST"),
    "sceneflow_final": (partial(_sceneflow, image_pass="final"), "TRAIN", "TEST"),
    "things_subset": (FlyingThings3DSubset, "train", "val"),
    "things_subset_final": (partial(FlyingThings3DSubset, image_pass="final"), "train", "val"),
    "kitti15": (Kitti2015, "training", "training"),
    "kitti12": (Kitti2012, "training", "training"),
    "kitti": (_kitti, "training", "training"),
    **{f"middlebury_{r}": (partial(MiddEval3, resolution=r), "training", "training") for r in "QHF"},
    "middlebury2014": (Middlebury2014, "perfect", "perfect"),
    "eth3d": (ETH3D, "training", "training"),
    "sintel": (Sintel, "training", "training"),
    "sintel_clean": (partial(Sintel, image_pass="clean"), "training", "training"),
    "scared": (Scared, "train", "train"),  # STTR scores train/ zero-shot
    "folder": (_folder, None, None),
}


def build_dataset(name: str, root: Optional[PathLike] = None, *, train: bool, split: Optional[str] = None,
                  transform: Optional[Transform] = None, synthetic: Optional[SyntheticConfig] = None,
                  length: int = 1000, seed: int = 0) -> StereoDataset:
    """A data set by name: ``synthetic`` (no files; ``length`` pairs of ``synthetic``), or one of
    :data:`DATASETS` under ``root``. ``split`` defaults to the usual training or evaluation split
    (``train``). ``folder``: ``root`` is a list file or a folder with ``left/``, ``right/`` and
    optional ``disparity/``, ``occlusion/``, ``disparity_right/`` subfolders (or ``split``/ those)."""
    if name == "synthetic":
        if split is not None:
            raise ValueError(f"the synthetic data set has no splits (got split {split!r})")
        return SyntheticStereo(length, synthetic, seed + (0 if train else EVAL_SEED_OFFSET), transform)
    if name not in DATASETS:
        raise ValueError(f"unknown data set {name!r}; choose from {['synthetic', *DATASETS]}")
    if root is None:
        raise ValueError(f"data set {name!r} needs a root folder (--data_root)")
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"data root {root} does not exist")
    builder, train_split, eval_split = DATASETS[name]
    return builder(root, split or (train_split if train else eval_split), transform=transform)
