"""``aauformer demo`` (behind ``make demo``): the Middlebury motorcycle pair bundled with
scikit-image through ``predict``, scored against its ground truth beside OpenCV StereoSGBM.

Outputs in ``demo_output/``: what ``predict`` writes (colour and 16-bit disparity, ``.npy``,
``.pfm``, occlusion, depth in metres and a PLY point cloud from the pair's calibration), SGBM's
disparity, ``comparison.png`` (left image, both disparities, ground truth, error maps) and
``results.json``. Scores cover all ground-truth pixels (the pair has no occlusion mask). A rerun
replaces an earlier demo's outputs; a folder holding any other file is refused.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import aau_kernels as ak

from .cli import command_main
from .config import STRIDES
from .data.motorcycle import MOTORCYCLE_CALIBRATION, motorcycle_files, motorcycle_ground_truth
from .inference import BACKENDS, PRECISIONS, Predictor, load_model, resolve_device
from .io import read_image, write_image
from .metrics import disparity_errors
from .predict import OUTPUTS, CalibrationSource, check_output_folder, output_stems, predict_pairs
from .sgbm import SGBMParams, fill_row_holes, sgbm_disparity
from .viz import colorize_disparity, comparison_figure, error_image

UNTRAINED = ("WEIGHTS ARE UNTRAINED (random initialisation, seed 0): AAUformer's disparity below is not a "
             "stereo estimate and its errors are those of noise. Pass --checkpoint with trained weights.")
# 64 disparities cover the pair's range (7.2 .. 59.9 px).
DEMO_SGBM = SGBMParams(num_disparities=64, block_size=3)
OWN_FILES = ("sgbm_disp.png", "sgbm.npy", "comparison.png", "results.json")


def check_output_dir(out: Path, stem: str) -> None:
    """Refuse a folder that holds anything but an earlier demo's outputs, which a rerun replaces."""
    check_output_folder(out)
    ours = {f"{stem}{suffix}" for suffix in OUTPUTS.values()} | set(OWN_FILES)
    foreign = sorted(p.name for p in out.iterdir() if p.name not in ours) if out.exists() else []
    if foreign:
        raise ValueError(f"{out} holds files the demo does not write ({', '.join(foreign[:3])}"
                         f"{', ...' if len(foreign) > 3 else ''}); choose another --output_dir")


def run_demo(output_dir: str = "demo_output", checkpoint: str | None = None, stride: int = 3,
             device: str = "auto", backend: str | None = None, precision: str = "fp32") -> dict:
    out = Path(output_dir)
    left_path, right_path = motorcycle_files()
    [stem] = output_stems([left_path])
    check_output_dir(out, stem)
    gt = motorcycle_ground_truth()
    max_disp = float(np.nanmax(np.where(np.isfinite(gt), gt, np.nan)))

    torch_device = resolve_device(device)
    model, trained = load_model(checkpoint, torch_device, backend)
    predictor = Predictor(model, stride, precision)
    left, right = read_image(left_path, "left image"), read_image(right_path, "right image")
    predictor(left[:64, :64], right[:64, :64])  # warm-up (allocator, kernels)
    calib = MOTORCYCLE_CALIBRATION
    source = CalibrationSource(focal=calib.fx, baseline=calib.baseline, doffs=calib.doffs, cx=calib.cx, cy=calib.cy)
    [result] = predict_pairs([(left_path, right_path)], predictor, out, tuple(OUTPUTS), source, max_disp=max_disp)
    if "error" in result:
        raise RuntimeError(f"predict failed on the motorcycle pair: {result['error']}")
    ours = np.load(out / f"{stem}.npy")

    start = time.perf_counter()
    sgbm_raw = sgbm_disparity(left, right, DEMO_SGBM)
    sgbm_seconds = time.perf_counter() - start
    sgbm_dense = fill_row_holes(sgbm_raw)
    write_image(out / "sgbm_disp.png", colorize_disparity(sgbm_dense, max_disp))
    np.save(out / "sgbm.npy", sgbm_raw)

    rows = {
        "aauformer": {"seconds": result["seconds"], **disparity_errors(ours, gt)},
        "sgbm_row_filled": {"seconds": sgbm_seconds, **disparity_errors(sgbm_dense, gt)},
        "sgbm_own_pixels": {"seconds": sgbm_seconds, **disparity_errors(sgbm_raw, gt)},
    }
    label = "AAUformer" + ("" if trained else " (UNTRAINED)")
    comparison_figure(out / "comparison.png", [
        ("left image", left),
        (f"{label}: EPE {rows['aauformer']['epe']:.2f}, bad-3 {rows['aauformer']['bad3']:.1f} %",
         colorize_disparity(ours, max_disp)),
        (f"SGBM, rows filled: EPE {rows['sgbm_row_filled']['epe']:.2f}, bad-3 {rows['sgbm_row_filled']['bad3']:.1f} %",
         colorize_disparity(sgbm_dense, max_disp)),
        ("ground truth (black: none)", colorize_disparity(gt, max_disp)),
        (f"{label} error (blue: within 3 px or 5 %)", error_image(ours, gt)),
        ("SGBM error, rows filled", error_image(sgbm_dense, gt)),
    ], title="Middlebury 2014 Motorcycle (scikit-image, 741x500); colour scale 0 .. "
             f"{max_disp:.0f} px" + ("" if trained else "; AAUformer weights untrained"))

    served = ak.dispatch.backend_for(torch_device, model.cfg.backend)
    written = sorted({p.name for p in out.iterdir()} | {"results.json"})
    summary = {"trained": trained, "checkpoint": checkpoint, "stride": stride, "device": str(torch_device),
               "backend": served, "precision": precision, "sgbm": DEMO_SGBM.describe(), "results": rows,
               "gt_pixels": int(np.isfinite(gt).sum()), "outputs": written}
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    _report(summary, model, out)
    return summary


def _report(summary: dict, model, out: Path) -> None:
    params = sum(p.numel() for p in model.parameters()) / 1e6
    print(f"\nAAUformer {params:.2f} M parameters, stride {summary['stride']}, {summary['device']}, "
          f"backend {summary['backend']}, {summary['precision']}")
    if not summary["trained"]:
        print(UNTRAINED)
    print(f"Middlebury motorcycle 741x500, scored on all {summary['gt_pixels']} ground-truth pixels "
          "(occluded ones included; no occlusion mask ships with the pair):")
    print(f"{'method':<34}{'time':>9}{'density':>9}{'EPE':>8}{'bad-2':>8}{'bad-3':>8}")
    names = {"aauformer": "AAUformer" + ("" if summary["trained"] else " (untrained)"),
             "sgbm_row_filled": "OpenCV SGBM, holes row-filled", "sgbm_own_pixels": "OpenCV SGBM, own pixels only"}
    for key, name in names.items():
        r = summary["results"][key]
        print(f"{name:<34}{r['seconds'] * 1000:>7.0f}ms{r['density']:>8.1f}%{r['epe']:>8.2f}{r['bad2']:>7.1f}%"
              f"{r['bad3']:>7.1f}%")
    s = summary["sgbm"]
    print(f"SGBM: {s['mode']} mode, blockSize {s['block_size']}, numDisparities {s['num_disparities']}, "
          f"minDisparity {s['min_disparity']}, P1 {s['P1']}, P2 {s['P2']}, uniquenessRatio {s['uniqueness_ratio']}, "
          f"speckle {s['speckle_window_size']}/{s['speckle_range']}, disp12MaxDiff {s['disp12_max_diff']}, "
          f"preFilterCap {s['pre_filter_cap']}")
    print(f"wrote {', '.join(summary['outputs'])} to {out}/")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output_dir", default="demo_output")
    parser.add_argument("--checkpoint", default=None, help="safetensors checkpoint (default: untrained weights)")
    parser.add_argument("--stride", type=int, default=3, choices=STRIDES)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--backend", default="auto", choices=BACKENDS)
    parser.add_argument("--precision", default="fp32", choices=tuple(PRECISIONS))


def run(args: argparse.Namespace) -> int:
    run_demo(args.output_dir, args.checkpoint, args.stride, args.device, args.backend, args.precision)
    return 0


if __name__ == "__main__":
    sys.exit(command_main("demo"))
