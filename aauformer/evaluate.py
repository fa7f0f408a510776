"""``aauformer evaluate``: EPE, bad-1/2/3, KITTI D1 and occlusion IoU on a data set, with the
masks each number is computed on stated in the output; a table and JSON.

Per mask, the table gives the mean over images (each image weighs the same) and the value
pooled over all pixels; the JSON adds every image's numbers.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from aau_kernels.dispatch import backend_for

from .cli import check_output_file, command_main, parse_range, parse_size
from .config import STRIDES
from .data import DATASETS, SyntheticConfig, build_dataset, pairs_with_ground_truth
from .data.motorcycle import MotorcycleDataset
from .inference import BACKENDS, PRECISIONS, add_size_arguments, load_model, predictor_from_args, resolve_device
from .metrics import MetricAccumulator
from .sgbm import SGBMParams, fill_row_holes, sgbm_disparity

# What "all" and "noc" mean for each data set, and the numbers its benchmark reports.
ALL_NOC = {
    "things": ("finite GT", "all, minus pixels failing the left/right disparity check (> 1 px)", "EPE, bad-1"),
    "things_subset": ("finite GT", "all, minus disparity_occlusions/left/*.png", "EPE, bad-1"),
    "kitti15": ("disp_occ_0 > 0", "disp_noc_0 > 0", "D1 (all, noc)"),
    "kitti12": ("disp_occ > 0", "disp_noc > 0", "bad-3 = Out-All / Out-Noc (3 px)"),
    "kitti": ("disp_occ(_0) > 0", "disp_noc(_0) > 0", "D1 (2015), bad-3 (2012)"),
    **{f"middlebury_{r}": ("finite disp0GT", "mask0nocc == 255", "bad-2 (noc)") for r in "QHF"},
    "middlebury2014": ("finite disp0", "all, minus pixels failing the disp0/disp1 check (> 1 px)", "bad-2"),
    "eth3d": ("finite disp0GT", "mask0nocc == 255", "bad-1 (noc)"),
    "sintel": ("disparity > 0", "all, minus occlusions/ and outofframe/", "EPE, bad-3 (as STTR reports)"),
    "scared": ("disparity > 0 and finite", "all, minus occlusion/ == 128", "EPE, bad-3 (noc: STTR zeroes occluded GT)"),
    "folder": ("disparity > 0 and finite", "all, minus the occlusion files (or derived occlusion)", ""),
    "synthetic": ("every pixel (exact GT)", "all, minus the exact occlusion mask", ""),
    "motorcycle": ("finite GT (inf = none); the pair ships no occlusion mask", None, "EPE, bad-2, bad-3"),
}
ALL_NOC["sceneflow"] = ALL_NOC["things"]  # its evaluation split is FlyingThings3D's TEST
ALL_NOC |= {f"{name}_final": ALL_NOC[name] for name in ("things", "things_subset", "sceneflow")}  # same GT
ALL_NOC["sintel_clean"] = ALL_NOC["sintel"]
DEFAULT_MAX_DISP = {name: 192.0 for name in ALL_NOC if name.startswith(("things", "sceneflow"))}  # the usual range
COLUMNS = ("images", "density", "epe", "bad1", "bad2", "bad3", "d1")


def mask_descriptions(dataset: str, max_disp: Optional[float]) -> dict:
    all_text, noc_text, _ = ALL_NOC[dataset]
    limit = f" and GT < {max_disp:g} px" if max_disp is not None else ""
    masks = {"all": all_text + limit}
    if noc_text:
        masks["noc"] = noc_text + limit
    return masks


def _dataset(args):
    if args.dataset == "motorcycle":
        if args.split is not None:
            raise ValueError(f"the motorcycle pair has no splits (got --split {args.split})")
        return MotorcycleDataset()
    synthetic = SyntheticConfig(*args.synthetic_size, *args.synthetic_disparity)
    return build_dataset(args.dataset, args.data_root, train=False, split=args.split, synthetic=synthetic,
                         length=args.synthetic_length)


def _image(t: torch.Tensor) -> np.ndarray:
    return t.permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def score_images(dataset, indices: Sequence[int], masks: dict, max_disp: Optional[float], predict, *,
                 warm_up: bool = False, progress: bool = False, verbose: bool = False,
                 desc: str = "evaluate") -> tuple[dict, list, float]:
    """Score ``predict(left, right) -> (disparity, occlusion probability or None)`` (uint8 RGB
    arrays in) on the samples ``indices`` of ``dataset``, on the ``masks`` named by
    :func:`mask_descriptions`. Returns (summary, per-image records, seconds spent predicting);
    ``warm_up`` runs the first pair once untimed (allocator, kernel compilation)."""
    from tqdm import tqdm

    scores = MetricAccumulator()
    seconds = 0.0
    for position, index in enumerate(tqdm(indices, desc=desc, unit="pair", disable=not progress, leave=False)):
        sample = dataset[index]
        left, right = _image(sample["left"]), _image(sample["right"])
        if position == 0 and warm_up:
            predict(left, right)
        start = time.perf_counter()
        disparity, occ_prob = predict(left, right)
        seconds += time.perf_counter() - start
        gt, valid, occ = sample["disp"].numpy(), sample["valid"].numpy(), sample["occ"].numpy()
        if max_disp is not None:
            valid = valid & (gt < max_disp)
        image_masks = {"all": valid}
        has_occ = "noc" in masks
        if has_occ:
            image_masks["noc"] = valid & ~occ
        record = scores.add(sample["name"], disparity, gt, image_masks, occ_prob if has_occ else None,
                            occ if has_occ else None, valid)
        if verbose:
            print(f"{sample['name']}: " + ", ".join(f"{m} EPE {record[m]['epe']:.3f}" for m in image_masks),
                  file=sys.stderr)
    return scores.summary(), scores.images, seconds


def evaluate(args: argparse.Namespace) -> dict:
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be at least 1, got {args.limit}")
    if args.max_disp is not None and not args.max_disp > 0:
        raise ValueError(f"--max_disp must be > 0, got {args.max_disp:g}")
    dataset = _dataset(args)
    count = len(dataset) if args.limit is None else min(args.limit, len(dataset))
    split = args.split or (DATASETS[args.dataset][2] if args.dataset in DATASETS else None)
    if pairs_with_ground_truth(dataset, count) == 0:
        where = f"split {split} of {args.dataset}" if split else args.dataset
        raise ValueError(f"{where}: none of its {count} pairs has a ground-truth disparity file, so there is "
                         "nothing to score (predict writes disparities for pairs without ground truth)")
    max_disp = args.max_disp if args.max_disp is not None else DEFAULT_MAX_DISP.get(args.dataset)
    masks = mask_descriptions(args.dataset, max_disp)
    info = {"dataset": args.dataset, "data_root": args.data_root, "split": split, "images": count,
            "method": args.method, "masks": masks, "max_disp": max_disp}
    if args.method == "aauformer":
        device = resolve_device(args.device)
        model, trained = load_model(args.checkpoint, device, args.backend, args.model)
        predictor = predictor_from_args(model, args)
        info |= {"checkpoint": args.checkpoint, "trained": trained, "stride": args.stride,
                 "precision": args.precision, "device": str(device),
                 "backend": backend_for(device, args.backend), "scale": args.scale, "max_size": args.max_size,
                 "tile": predictor.tile, "tile_overlap": predictor.tile_overlap}

        def predict(left, right):
            pred = predictor(left, right)
            return pred.disparity, pred.occlusion
    else:
        sgbm = SGBMParams(num_disparities=args.sgbm_disparities, block_size=args.sgbm_block)
        info |= {"sgbm": sgbm.describe(), "sgbm_scoring": "row-filled (dense)" if args.sgbm_fill else
                 "predicted pixels only (see density)"}

        def predict(left, right):
            disparity = sgbm_disparity(left, right, sgbm)
            return (fill_row_holes(disparity) if args.sgbm_fill else disparity), None

    summary, per_image, seconds = score_images(dataset, range(count), masks, max_disp, predict,
                                               warm_up=args.method == "aauformer", progress=args.progress,
                                               verbose=args.verbose)
    info |= {"seconds_per_image": seconds / max(count, 1), "results": summary, "per_image": per_image}
    return info


def format_table(result: dict) -> str:
    split = f" {result['split']}" if result["split"] else ""
    lines = [f"{result['dataset']}{split} ({result['images']} images), method {result['method']}"]
    if result["method"] == "aauformer":
        lines[0] += (f", {'trained checkpoint ' + str(result['checkpoint']) if result['trained'] else 'UNTRAINED weights'}"
                     f", stride {result['stride']}, {result['precision']}, {result['device']}")
        if result.get("tile"):
            lines[0] += f", {result['tile']}-row bands overlapping by {result['tile_overlap']}"
    else:
        lines[0] += f", {result['sgbm_scoring']}"
    lines.append("masks (pixels scored):")
    lines += [f"  {name}: {text}" for name, text in result["masks"].items()]
    _, _, official = ALL_NOC[result["dataset"]]
    if official:
        lines.append(f"benchmark metric: {official}")
    # KITTI's devkit pools D1 over all pixels of all images; Middlebury and ETH3D average images.
    header = ["mask", "over", "images", "density %", "EPE px", "bad-1 %", "bad-2 %", "bad-3 %", "D1 %"]
    rows = []
    for name in result["masks"]:
        mean, pooled = result["results"][name]["mean"], result["results"][name]["pooled"]
        rows.append([name, "image mean", str(mean["images"])] + [f"{mean[k]:.2f}" for k in COLUMNS[1:]])
        rows.append([name, "all pixels", str(mean["images"])] + [f"{pooled[k]:.2f}" for k in COLUMNS[1:]])
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines.append("  ".join(h.rjust(w) for h, w in zip(header, widths)))
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    if "occ_iou" in result["results"]:
        iou = result["results"]["occ_iou"]
        lines.append(f"occlusion IoU (prob > 0.5 against the occlusion GT, GT pixels): "
                     f"{iou['mean']:.3f} mean, {iou['pooled']:.3f} pooled")
    lines.append(f"time: {result['seconds_per_image'] * 1000:.0f} ms per image "
                 f"({1 / result['seconds_per_image'] if result['seconds_per_image'] else math.inf:.2f} images/s)")
    return "\n".join(lines)


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, choices=("synthetic", "motorcycle", *DATASETS))
    parser.add_argument("--data_root", default=None)
    parser.add_argument("--split", default=None, help="default: the data set's evaluation split")
    parser.add_argument("--limit", type=int, default=None, help="evaluate the first N images only")
    parser.add_argument("--max_disp", type=float, default=None,
                        help="score only GT below this (default: 192 for SceneFlow, none otherwise)")
    parser.add_argument("--method", default="aauformer", choices=("aauformer", "sgbm"))
    parser.add_argument("--checkpoint", "--restore_ckpt", default=None)
    parser.add_argument("--model", default="base", choices=("base", "middle", "large"))
    parser.add_argument("--stride", type=int, default=3, choices=STRIDES)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--backend", default="auto", choices=BACKENDS)
    parser.add_argument("--precision", default="fp32", choices=tuple(PRECISIONS))
    add_size_arguments(parser)
    parser.add_argument("--sgbm_disparities", type=int, default=128, help="SGBM numDisparities (multiple of 16)")
    parser.add_argument("--sgbm_block", type=int, default=3, help="SGBM blockSize")
    parser.add_argument("--sgbm_sparse", dest="sgbm_fill", action="store_false",
                        help="score SGBM on its own pixels only (default: fill holes along rows first)")
    parser.add_argument("--synthetic_size", type=parse_size, default=(96, 160), metavar="HxW")
    parser.add_argument("--synthetic_disparity", type=parse_range, default=(2.0, 24.0), metavar="MIN,MAX")
    parser.add_argument("--synthetic_length", type=int, default=20)
    parser.add_argument("--json", default=None, help="write the full result (per image too) to this file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    parser.add_argument("-v", "--verbose", action="store_true", help="print each image's EPE")
    parser.add_argument("--no_progress", dest="progress", action="store_false", help="no tqdm progress bar")


def run(args: argparse.Namespace) -> int:
    if args.json:
        check_output_file(Path(args.json), args.overwrite)
    result = evaluate(args)
    print(format_table(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(_json_safe(result), indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(command_main("evaluate"))
