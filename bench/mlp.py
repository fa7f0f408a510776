"""Benchmark: the Swin blocks' MLP with its residual add at 960×540, stride 2 (``aau_kernels.mlp``), one GPU.

Each model level's MLP input (left and right views in one batch, the token grid padded as the
model pads it) in bf16, as the second norm writes it under the model's autocast, with the
float32 residual stream; the hidden widths of the three presets (mlp ratios 2, 3, 3.25).
Competitors: the ``torch`` backend (nn.Linear's cuBLAS GEMMs with their bias, the GELU, the
second GEMM, the residual add: what the model ran before the op) and ``triton``; forward, and
forward+backward (gradients of x, both weights and biases and the residual). Median ms
(do_bench) and in a CUDA graph, peak extra memory; floors: bytes = one read of x and the
residual and one write of the output (forward), FLOPs = 2·tokens·2·C·H (forward);
``GB/s`` is floor bytes over graph time.

Run from the repository root: ``python -m bench.mlp --out DIR`` (a minute or two).
"""
from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

import aau_kernels as ak
from aauformer.config import LEVELS, PRESETS, preset
from aauformer.conv import round_up
from bench.common import compare_impls, write_results

HEIGHT, WIDTH, STRIDE = 540, 960, 2
COLUMNS = ["preset", "level", "tokens", "C→H", "mode", "impl", "ms", "graph_ms", "host_ms", "peak_mb", "GB/s",
           "TFLOP/s", "× torch", "max_rel_diff", "error"]


def specs() -> list[dict]:
    """One MLP shape per (preset, level): tokens of both views at stride 2, channels, hidden."""
    cfg = preset("base")
    rows, cols = (round_up(n, 8 * STRIDE) // STRIDE for n in (HEIGHT, WIDTH))  # the model's padding to 8s
    out = []
    for name in PRESETS:
        ratio = preset(name).mlp_ratio
        for level in range(LEVELS):
            c = cfg.embed_dim * 2 ** level
            out.append(dict(preset=name, level=level, tokens=2 * (rows >> level) * (cols >> level), c=c,
                            hidden=int(round(c * ratio))))
    return out


def case(spec: dict, seed: int = 0):
    """(x, w1, b1, w2, b2, residual) on the GPU: bf16 input, float32 parameters and residual."""
    gen = torch.Generator(device="cuda").manual_seed(seed)
    t, c, h = spec["tokens"], spec["c"], spec["hidden"]

    def randn(*shape, scale=1.0):
        return scale * torch.randn(*shape, generator=gen, device="cuda")

    return (randn(t, c).bfloat16(), randn(h, c, scale=c ** -0.5), randn(h, scale=0.1), randn(c, h, scale=h ** -0.5),
            randn(c, scale=0.1), randn(t, c))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    rows = []
    for spec in specs():
        tensors = case(spec)
        x, residual = tensors[0], tensors[-1]
        floor_bytes = x.numel() * x.element_size() + 2 * residual.numel() * residual.element_size()
        flops = 4 * spec["tokens"] * spec["c"] * spec["hidden"]
        grad = torch.randn_like(residual)
        for mode in ("fwd", "fwd+bwd"):
            leaves = [t.detach().requires_grad_(mode == "fwd+bwd") for t in tensors]

            def run(impl, mode=mode, leaves=leaves):
                with torch.autocast("cuda", dtype=torch.bfloat16):
                    out = ak.mlp(*leaves[:5], residual=leaves[5], backend=impl)
                return out if mode == "fwd" else torch.autograd.grad(out, leaves, grad)

            forward = mode == "fwd"
            rows += compare_impls(run, ("torch", "triton"),
                                  {"preset": spec["preset"], "level": spec["level"], "tokens": spec["tokens"],
                                   "C→H": f"{spec['c']}→{spec['hidden']}", "mode": mode},
                                  floor_bytes if forward else None, flops if forward else None,
                                  context=contextlib.nullcontext if forward else torch.enable_grad)
    notes = (f"{HEIGHT}×{WIDTH}, stride {STRIDE}, both views, bf16 autocast, float32 residual and parameters. "
             "× torch: the torch backend's graph time over ours; max_rel_diff: ours against it (output, or all "
             "gradients concatenated), relative to its largest magnitude (it rounds the hidden before the GELU "
             "and the output before the residual add).")
    write_results("mlp", rows, COLUMNS, Path(args.out) if args.out else None, notes)


if __name__ == "__main__":
    main()
