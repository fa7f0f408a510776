"""Benchmark: the model's linears with their layer norms and residual adds (``aau_kernels.linear``), one GPU.

The Swin blocks' [layer norm + qkv] (C → 3C) and [projection + residual] (C → C, the float32
stream added) and PatchMerging's [layer norm + reduction] (4C → 2C, no bias) at every level, at
960×540, stride 2, both views (level l: 2 · 272 · 480 / 4^l tokens, C = 48 · 2^l), in bf16 as
under the model's autocast. Competitors: ``torch`` (torch's layer norm, cuBLAS, the add),
``norm+cuBLAS`` (what the model ran before this op: our layer norm kernel, then cuBLAS's
product, then the add) and ``triton`` (one kernel). Median ms (do_bench) and in a CUDA graph,
peak extra memory; the floor reads x (and the residual) and writes the output once.

Run from the repository root: ``python -m bench.linear --out DIR`` (under a minute).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
import torch.nn.functional as F

import aau_kernels as ak
from bench.common import compare_impls, write_results

LEVEL0_TOKENS = 2 * 272 * 480
EMBED = 48
# (name, level, input features, output features, norm, bias, residual, calls in one forward)
LAYERS = [(f"{kind} l{level}", level, k * EMBED * 2 ** level, n * EMBED * 2 ** level, norm, bias, residual, calls)
          for level in range(4)
          for kind, k, n, norm, bias, residual, calls in (("LN+qkv", 1, 3, True, True, False, 4),
                                                         ("proj+residual", 1, 1, False, True, True, 4))] + [
    (f"merge l{level}→{level + 1}", level + 1, 4 * EMBED * 2 ** level, 2 * EMBED * 2 ** level, True, False, False, 1)
    for level in range(3)]
COLUMNS = ["layer", "tokens", "K→N", "calls", "impl", "ms", "graph_ms", "host_ms", "peak_mb", "GB/s", "× norm+cuBLAS",
           "max_rel_diff", "error"]
IMPLS = ("norm+cuBLAS", "torch", "triton")  # the first is the baseline of × and max_rel_diff


def case(level, k, n, norm, bias, residual, seed=0):
    """(x, weight, bias, norm_weight, norm_bias, residual): x float32 (the stream) before a norm,
    else bf16 (the attention's output); weights bf16 as ``autocast_weights`` leaves them."""
    gen = torch.Generator(device="cuda").manual_seed(seed)
    tokens = LEVEL0_TOKENS // 4 ** level

    def randn(*shape, dtype=torch.float32):
        return torch.randn(*shape, generator=gen, device="cuda").to(dtype)

    x = randn(tokens, k, dtype=torch.float32 if norm else torch.bfloat16)
    return (x, randn(n, k, dtype=torch.bfloat16) / k ** 0.5, randn(n, dtype=torch.bfloat16) if bias else None,
            1 + 0.1 * randn(k) if norm else None, 0.1 * randn(k) if norm else None,
            randn(tokens, n) if residual else None)


def run(impl, x, weight, bias, norm_weight, norm_bias, residual):
    if impl != "norm+cuBLAS":
        return ak.linear(x, weight, bias, norm_weight=norm_weight, norm_bias=norm_bias, residual=residual,
                         backend=impl)
    if norm_weight is not None:
        x = ak.layer_norm(x, norm_weight, norm_bias, out_dtype=torch.bfloat16, backend="triton")
    out = F.linear(x, weight, bias)
    return out if residual is None else residual + out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    rows = []
    for name, level, k, n, norm, bias, residual, calls in LAYERS:
        tensors = case(level, k, n, norm, bias, residual)
        x = tensors[0]
        floor_bytes = x.numel() * x.element_size() + x.shape[0] * n * (8 if residual else 2)
        rows += compare_impls(lambda impl: run(impl, *tensors), IMPLS,
                              {"layer": name, "tokens": x.shape[0], "K→N": f"{k}→{n}", "calls": calls}, floor_bytes,
                              context=lambda: torch.autocast("cuda", dtype=torch.bfloat16))
    total = {impl: sum(r["calls"] * r.get("graph_ms", 0.0) for r in rows if r["impl"] == impl) for impl in IMPLS}
    notes = (f"960×540, stride 2, both views, bf16 products (autocast), float32 stream. Per forward of the model "
             f"(calls × graph time, the Swin blocks and PatchMerging): " + ", ".join(
                 f"{impl} {ms:.3f} ms" for impl, ms in total.items())
             + ". × norm+cuBLAS: the model's former path's graph time over ours; max_rel_diff: ours against it.")
    print(notes)
    write_results("linear", rows, COLUMNS, Path(args.out) if args.out else None, notes)


if __name__ == "__main__":
    main()
