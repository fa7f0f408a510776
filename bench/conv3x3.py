"""Benchmark: the context adjustment layer's 3×3 convolutions at 960×540 (``aau_kernels.conv3x3``), one GPU.

Each distinct convolution of the layer at full resolution, batch 1, in bf16 (as under the
model's autocast), channels-last: disp_in and the occlusion branch's first (8 → 16 channels:
disparity or occlusion, image, ones, padding), a residual block's conv1 (1 + 16 → 64, ReLU: the
disparity as the lead channel, then the features) and conv2 (64 → 16, + the block's input), the
occlusion branch's 16 → 16 (with and without a ReLU) and the 16 → 8 outputs. Competitors: the
``torch`` backend (cuDNN's convolution, then the in-place ReLU or the add: what the model runs
without the fused kernel) and ``triton``, each given the weights in bf16 as the model hands them
over (contiguous; in the kernel's layout for triton). Median ms (do_bench) and in a CUDA graph,
peak extra memory; floors: bytes = one read of the input (and the residual) and one write of
the output, FLOPs = 2·pixels·9·(L + C)·O; ``GB/s`` is floor bytes over graph time.

Run from the repository root: ``python -m bench.conv3x3 --out DIR`` (under a minute). The
launch search of the block's layers is ``bench.tune``'s (``--kernels conv3x3_conv1,conv3x3_conv2``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

import aau_kernels as ak
from bench.common import compare_impls, write_results

HEIGHT, WIDTH = 540, 960
# (name, lead channels, input channels, output channels, epilogue, calls in one forward)
LAYERS = [("disp_in, occ 8→16", 0, 8, 16, None, 2), ("block conv1", 1, 16, 64, "relu", 8),
          ("block conv2", 0, 64, 16, "residual", 8), ("occ 16→16", 0, 16, 16, None, 1),
          ("occ 16→16 relu", 0, 16, 16, "relu", 2), ("out 16→8", 0, 16, 8, None, 2)]
COLUMNS = ["layer", "C→O", "epilogue", "calls", "impl", "ms", "graph_ms", "host_ms", "peak_mb", "GB/s", "TFLOP/s",
           "× torch", "max_rel_diff", "error"]


def case(lead_c, c, o, epilogue, dtype=torch.bfloat16, seed=0):
    """(x, weight, bias, residual, lead) of a layer, on the GPU."""
    gen = torch.Generator(device="cuda").manual_seed(seed)
    x = torch.randn(1, c, HEIGHT, WIDTH, generator=gen, device="cuda").to(dtype).contiguous(
        memory_format=torch.channels_last)
    lead = torch.randn(1, lead_c, HEIGHT, WIDTH, generator=gen, device="cuda").to(dtype) if lead_c else None
    weight = torch.randn(o, lead_c + c, 3, 3, generator=gen, device="cuda") / (3 * (lead_c + c) ** 0.5)
    bias = 0.1 * torch.randn(o, generator=gen, device="cuda")
    residual = None
    if epilogue == "residual":
        residual = torch.randn(1, o, HEIGHT, WIDTH, generator=gen, device="cuda").to(dtype).contiguous(
            memory_format=torch.channels_last)
    return x, weight, bias, residual, lead


def prepared(impl, weight, bias, dtype):
    """A layer's weight and bias in x's dtype as the model hands them to ``impl`` (prepared once,
    outside the timing: the model's compiled forward computes them in its weight-norm kernel):
    contiguous for torch, in the kernel's layout (``conv3x3_tap_major``) for triton."""
    weight = ak.conv3x3_tap_major(weight, dtype) if impl == "triton" else weight.to(dtype)
    return weight, bias.to(dtype)


def run(impl, x, weight, bias, residual, lead, epilogue):
    return ak.conv3x3(x, weight, bias, relu=epilogue == "relu", residual=residual, lead=lead, backend=impl)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    rows = []
    for name, lead_c, c, o, epilogue, calls in LAYERS:
        x, weight, bias, residual, lead = case(lead_c, c, o, epilogue)
        pixels = x.shape[0] * HEIGHT * WIDTH
        floor_bytes = pixels * (lead_c + c + o + (o if residual is not None else 0)) * x.element_size()
        flops = 2 * pixels * 9 * (lead_c + c) * o
        channels = f"{lead_c} + {c}→{o}" if lead_c else f"{c}→{o}"
        weights = {impl: prepared(impl, weight, bias, x.dtype) for impl in ("torch", "triton")}
        rows += compare_impls(
            lambda impl: run(impl, x, *weights[impl], residual, lead, epilogue),
            ("torch", "triton"), {"layer": name, "C→O": channels, "epilogue": epilogue or "", "calls": calls},
            floor_bytes, flops)
    total = {impl: sum(r["calls"] * r.get("graph_ms", 0.0) for r in rows if r["impl"] == impl) for impl in ("torch", "triton")}
    notes = (f"{HEIGHT}×{WIDTH}, batch 1, bf16, channels-last. Per forward of the model (calls × graph time): "
             f"torch {total['torch']:.3f} ms, triton {total['triton']:.3f} ms. × torch: the torch backend's "
             "graph time over ours; max_rel_diff: ours against it (it rounds before the epilogue).")
    print(notes)
    write_results("conv3x3", rows, COLUMNS, Path(args.out) if args.out else None, notes)


if __name__ == "__main__":
    main()
