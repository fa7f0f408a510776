"""``aauformer predict -l LEFT -r RIGHT -o OUT``: disparity, occlusion and (with a calibration)
depth and point clouds for your own rectified pairs.

LEFT and RIGHT are files, quoted globs or folders (paired in sorted order). Per pair, in OUT:
``<stem>_disp.png`` (colour), ``<stem>.npy`` (float32 disparity, left-view pixels),
``<stem>.pfm``, ``<stem>_disp16.png`` (KITTI 16-bit, d·256), ``<stem>_occ.png`` (white =
occluded), and with ``--calib`` ``<stem>_depth.npy`` (metres, NaN = none) and ``<stem>.ply``.
``<stem>`` is the left file's name, or its folder's name when the file name is generic
(``im0``, ``left``, ...) as in Middlebury and ETH3D; clashes get the folder name as a prefix,
then a number. A bad pair is reported and skipped; the exit status is 1 if any pair failed.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .cli import command_main
from .config import STRIDES
from .data.datasets import expand_paths
from .inference import (BACKENDS, PRECISIONS, Predictor, add_size_arguments, load_model, predictor_from_args,
                        resolve_device)
from .io import (Calibration, depth_to_points, disparity_to_depth, read_calibration, read_stereo_pair,
                 write_disparity_png, write_image, write_pfm, write_ply)
from .viz import COLORMAPS, colorize_disparity, occlusion_image

GENERIC_STEMS = {"im0", "im1", "left", "right", "image", "img", "view0", "view1", "view_0", "view_1",
                 "l", "r", "0", "1", "cam0", "cam1", "rgb", "color", "frame"}
OUTPUTS = {  # name -> file suffix after the stem
    "png": "_disp.png", "npy": ".npy", "pfm": ".pfm", "png16": "_disp16.png", "occ": "_occ.png",
    "depth": "_depth.npy", "ply": ".ply",
}
DEFAULT_OUTPUTS = ("png", "npy", "pfm", "png16", "occ")
NEEDS_CALIBRATION = ("depth", "ply")


def output_stems(lefts: Sequence[Path]) -> list[str]:
    """Distinct output names for the left images (see the module docstring)."""
    def parent(p: Path) -> str:
        return p.resolve().parent.name or "pair"

    named = [parent(p) if p.stem.lower() in GENERIC_STEMS else p.stem for p in lefts]
    named_count = Counter(named)
    stems = [f"{parent(p)}_{stem}" if named_count[stem] > 1 and p.stem.lower() not in GENERIC_STEMS else stem
             for p, stem in zip(lefts, named)]
    count = Counter(stems)
    taken = {stem for stem in stems if count[stem] == 1}  # a numbered name must not take one of these
    unique = []
    for stem in stems:
        if count[stem] == 1:
            unique.append(stem)
            continue
        n = 1
        while f"{stem}_{n}" in taken:
            n += 1
        taken.add(f"{stem}_{n}")
        unique.append(f"{stem}_{n}")
    return unique


def existing_outputs(pairs: Sequence[tuple[Path, Path]], out_dir: Path, outputs: Sequence[str]) -> list[Path]:
    """The output files of ``pairs`` already in ``out_dir`` (inputs among them are refused per pair)."""
    inputs = {p.resolve() for pair in pairs for p in pair}
    planned = (out_dir / f"{stem}{OUTPUTS[o]}" for stem in output_stems([p[0] for p in pairs]) for o in outputs)
    return [path for path in planned if path.exists() and path.resolve() not in inputs]


def check_output_folder(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"output folder {out_dir} is an existing file")


def pair_inputs(left: Sequence[str], right: Sequence[str]) -> list[tuple[Path, Path]]:
    lefts, rights = expand_paths(list(left)), expand_paths(list(right))
    if not lefts:
        raise ValueError(f"no left images match {' '.join(left)}")
    if len(lefts) != len(rights):
        raise ValueError(f"{len(lefts)} left images but {len(rights)} right images; they are paired in sorted order")
    return list(zip(lefts, rights))


@dataclass
class CalibrationSource:
    """Where each pair's calibration comes from: one file, ``auto`` (a ``calib.txt`` next to the
    left image, as in Middlebury and ETH3D), or explicit values."""

    file: Optional[str] = None
    focal: Optional[float] = None
    baseline: Optional[float] = None  # metres
    doffs: float = 0.0
    cx: Optional[float] = None
    cy: Optional[float] = None

    def __post_init__(self):
        if self.file and self.file != "auto" and not Path(self.file).is_file():
            raise FileNotFoundError(f"calibration file {self.file} does not exist")
        if (self.focal is None) != (self.baseline is None):
            raise ValueError("--focal and --baseline go together")
        if self.file and self.focal is not None:
            raise ValueError("give --calib or --focal/--baseline, not both")

    @property
    def given(self) -> bool:
        return bool(self.file) or self.focal is not None

    def for_image(self, left: Path, height: int, width: int) -> Calibration:
        if self.file:
            path = left.parent / "calib.txt" if self.file == "auto" else Path(self.file)
            calib = read_calibration(path)
            calib.check_image_size(height, width, path)
            return calib
        cx = (width - 1) / 2 if self.cx is None else self.cx
        cy = (height - 1) / 2 if self.cy is None else self.cy
        return Calibration(fx=self.focal, baseline=self.baseline, cx=cx, cy=cy, doffs=self.doffs)


def write_outputs(out_dir: Path, stem: str, left: np.ndarray, disparity: np.ndarray, occlusion: np.ndarray,
                  outputs: Sequence[str], calib: Optional[Calibration] = None, colormap: str = "turbo",
                  max_disp: Optional[float] = None, max_depth: Optional[float] = None) -> list[Path]:
    """Write the requested ``outputs`` for one pair; returns the paths written."""
    paths = {name: out_dir / f"{stem}{OUTPUTS[name]}" for name in outputs}
    if "png" in paths:
        write_image(paths["png"], colorize_disparity(disparity, max_disp, colormap))
    if "npy" in paths:
        np.save(paths["npy"], disparity.astype(np.float32))
    if "pfm" in paths:
        write_pfm(paths["pfm"], disparity)
    if "png16" in paths:
        write_disparity_png(paths["png16"], disparity)
    if "occ" in paths:
        write_image(paths["occ"], occlusion_image(occlusion))
    if calib is not None and ("depth" in paths or "ply" in paths):
        depth = disparity_to_depth(disparity, calib)
        if "depth" in paths:
            np.save(paths["depth"], depth)
        if "ply" in paths:
            x = np.arange(disparity.shape[1])[None, :]
            # Drop occluded pixels and those whose match leaves the right image (no real depth).
            keep = (occlusion < 0.5) & (x - disparity >= 0)
            if max_depth is not None:
                keep &= depth <= max_depth
            points, pixels = depth_to_points(depth, calib, keep)
            write_ply(paths["ply"], points, left[pixels[:, 0], pixels[:, 1]])
    return list(paths.values())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-l", "--left", "--left_imgs", nargs="+", required=True, help="left images: files, globs, folders")
    parser.add_argument("-r", "--right", "--right_imgs", nargs="+", required=True, help="right images, same forms")
    parser.add_argument("-o", "--output_dir", "--output_directory", default="predictions")
    parser.add_argument("--overwrite", action="store_true", help="replace output files left by an earlier run")
    parser.add_argument("--checkpoint", "--restore_ckpt", default=None,
                        help="safetensors checkpoint (default: untrained weights, with a warning)")
    parser.add_argument("--model", default="base", choices=("base", "middle", "large"),
                        help="model size when no checkpoint is given")
    parser.add_argument("--stride", type=int, default=3, choices=STRIDES, help="attention stride (larger: less memory)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N")
    parser.add_argument("--backend", default="auto", choices=BACKENDS)
    parser.add_argument("--precision", default="fp32", choices=tuple(PRECISIONS))
    add_size_arguments(parser)
    parser.add_argument("--save", nargs="+", choices=tuple(OUTPUTS), default=None,
                        help=f"outputs (default: {' '.join(DEFAULT_OUTPUTS)}, plus depth ply with a calibration)")
    parser.add_argument("--colormap", default="turbo", choices=COLORMAPS)
    parser.add_argument("--max_disp", type=float, default=None, help="colour scale maximum (default: 99th percentile)")
    parser.add_argument("--calib", default=None,
                        help="Middlebury/ETH3D calib.txt or K.txt (K on line 1, baseline in m on line 2), or 'auto' "
                             "for a calib.txt next to each left image")
    parser.add_argument("--focal", type=float, default=None, help="focal length in pixels (instead of --calib)")
    parser.add_argument("--baseline", type=float, default=None, help="baseline in metres (instead of --calib)")
    parser.add_argument("--doffs", type=float, default=0.0, help="principal-point offset cx1 - cx0 in pixels")
    parser.add_argument("--cx", type=float, default=None, help="principal point (default: image centre)")
    parser.add_argument("--cy", type=float, default=None)
    parser.add_argument("--max_depth", type=float, default=None, help="leave points beyond this (m) out of the PLY")


def run(args: argparse.Namespace) -> int:
    calib_source = CalibrationSource(args.calib, args.focal, args.baseline, args.doffs, args.cx, args.cy)
    outputs = list(args.save or (*DEFAULT_OUTPUTS, *(NEEDS_CALIBRATION if calib_source.given else ())))
    if any(o in NEEDS_CALIBRATION for o in outputs) and not calib_source.given:
        raise ValueError("depth and ply outputs need --calib or --focal/--baseline")
    for name, value in (("max_disp", args.max_disp), ("max_depth", args.max_depth)):
        if value is not None and not value > 0:
            raise ValueError(f"--{name} must be > 0, got {value:g}")
    pairs = pair_inputs(args.left, args.right)
    out_dir = Path(args.output_dir)
    check_output_folder(out_dir)
    if any(Path(arg).is_dir() and Path(arg).resolve() == out_dir.resolve() for arg in (*args.left, *args.right)):
        raise ValueError(f"output folder {out_dir} is an input folder: a later run over it would read the "
                         "outputs as images; choose another --output_dir")
    existing = existing_outputs(pairs, out_dir, outputs)
    if existing and not args.overwrite:
        raise ValueError(f"{len(existing)} output files exist in {out_dir} (first: {existing[0].name}); "
                         "pass --overwrite to replace them or choose another --output_dir")
    device = resolve_device(args.device)
    model, trained = load_model(args.checkpoint, device, args.backend, args.model)
    predictor = predictor_from_args(model, args)
    if not trained:
        print("warning: no --checkpoint given; the weights are UNTRAINED (random), so the outputs are not "
              "stereo estimates", file=sys.stderr)
    results = predict_pairs(pairs, predictor, out_dir, outputs, calib_source, args.colormap,
                            args.max_disp, args.max_depth)
    failures = sum("error" in r for r in results)
    if failures:
        print(f"{failures} of {len(pairs)} pairs failed", file=sys.stderr)
    return 1 if failures else 0


def predict_pairs(pairs: Sequence[tuple[Path, Path]], predictor: Predictor, out_dir: Path, outputs: Sequence[str],
                  calib_source: Optional[CalibrationSource] = None, colormap: str = "turbo",
                  max_disp: Optional[float] = None, max_depth: Optional[float] = None) -> list[dict]:
    """Run and write every pair; a failing pair is reported on stderr and recorded with its
    ``error``, the others go on. Returns per pair ``left``, ``stem``, ``seconds``, ``paths``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    inputs = {p.resolve() for pair in pairs for p in pair}
    wants_calib = calib_source is not None and calib_source.given and any(o in NEEDS_CALIBRATION for o in outputs)
    results = []
    for (left_path, right_path), stem in zip(pairs, output_stems([p[0] for p in pairs])):
        result = {"left": left_path, "right": right_path, "stem": stem}
        try:
            clash = [t for t in ((out_dir / f"{stem}{OUTPUTS[o]}").resolve() for o in outputs) if t in inputs]
            if clash:
                raise ValueError(f"refusing to overwrite input {clash[0]}; choose another --output_dir")
            left, right = read_stereo_pair(left_path, right_path)
            h, w = left.shape[:2]
            calib = calib_source.for_image(left_path, h, w) if wants_calib else None
            start = time.perf_counter()
            pred = predictor(left, right)
            result["seconds"] = time.perf_counter() - start
            result["paths"] = write_outputs(out_dir, stem, left, pred.disparity, pred.occlusion, outputs, calib,
                                            colormap, max_disp, max_depth)
            print(f"{left_path} -> {out_dir / stem}*: {w}x{h}, {result['seconds'] * 1000:.0f} ms, disparity "
                  f"{float(pred.disparity.min()):.1f}..{float(pred.disparity.max()):.1f} px")
        except Exception as err:  # one bad pair must not stop the batch; the reason is reported
            result["error"] = str(err)
            print(f"error: {left_path} / {right_path}: {err}", file=sys.stderr)
        results.append(result)
    return results


if __name__ == "__main__":
    sys.exit(command_main("predict"))
