"""``aauformer demo``: the bundled Middlebury motorcycle pair through the model."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

import aau_kernels as ak

from .checkpoint import load_checkpoint
from .metrics import disparity_errors
from .model import build_model
from .viz import colorize_disparity, occlusion_image, write_rgb


def motorcycle_pair():
    """scikit-image's Middlebury 2014 motorcycle pair (ships inside the wheel): left, right, GT."""
    from skimage.data import stereo_motorcycle

    return stereo_motorcycle()


def run_demo(output_dir: str = "demo_output", checkpoint: str | None = None, stride: int = 3,
             device: str = "cpu", backend: str | None = None) -> dict:
    left, right, gt = motorcycle_pair()
    if checkpoint:
        model = load_checkpoint(checkpoint, map_location=device, backend=backend)
        trained = True
    else:
        torch.manual_seed(0)
        model = build_model("base", backend=backend).to(device)
        trained = False
    served = ak.dispatch.backend_for(torch.device(device), backend)

    model.predict(left[:64, :64], right[:64, :64], stride=stride)  # warm-up
    start = time.perf_counter()
    pred = model.predict(left, right, stride=stride)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    max_disp = float(np.nanmax(np.where(np.isfinite(gt), gt, np.nan)))
    write_rgb(out / "left.png", left)
    write_rgb(out / "disparity.png", colorize_disparity(pred.disparity, max_disp))
    write_rgb(out / "ground_truth.png", colorize_disparity(gt, max_disp))
    write_rgb(out / "occlusion.png", occlusion_image(pred.occlusion))
    np.save(out / "disparity.npy", pred.disparity)
    errors = disparity_errors(pred.disparity, gt)

    h, w = left.shape[:2]
    print(f"AAUformer base, {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters")
    if not trained:
        print("WEIGHTS ARE UNTRAINED (random initialisation, seed 0): the disparity below is not a "
              "stereo estimate. Pass --checkpoint to use trained weights.")
    print(f"input {w}x{h}, stride {stride}, device {device}, backend {served}: {seconds * 1000:.0f} ms")
    print(f"against ground truth ({errors['pixels']} pixels): EPE {errors['epe']:.2f} px, "
          f"bad-2 {errors['bad2']:.1f} %, bad-3 {errors['bad3']:.1f} %")
    print(f"wrote {', '.join(sorted(p.name for p in out.iterdir()))} to {out}/")
    return {"seconds": seconds, "backend": served, "trained": trained, **errors}
