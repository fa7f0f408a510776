"""Launch-parameter search for our kernels at the model's stride-2 shapes (GPU).

Each kernel's host code reads its launch parameters from one module-level setting; this
script swaps the setting and times the op, one parameter at a time from the shipped choice
(coordinate search: every value of a parameter with the best of the others so far, then the
next parameter; ``--rounds`` passes). Settings searched:

  window_fwd   window_attention.triton.FORWARD (programs per SM, warps, stages, register
               cap): forward, bf16
  window_bwd   window_attention.triton.BACKWARD: forward + backward, bf16
  row          row_attention.triton.launch_config (tile width, warps, stages),
               BACKWARD_PROGRAMS_PER_SM and DIAGONAL_GROUPS: forward + backward, bf16
               (forward timed too)
  sinkhorn     sinkhorn.triton.STRIP_STAGES, STRIP_ELEMS, ELEMS_PER_THREAD, SCORE_TILE,
               FORWARD_PROGRAMS_PER_SM: forward + backward at 270×480², lower mask, 10
               iterations (forward timed too)
  conv3x3      conv3x3.triton.BLOCK_PIXELS, NUM_WARPS, STAGES (and MASKED_CHANNEL_STAGES,
               set alike): the context adjustment layer's residual block at 960×540 in bf16
               (conv1 1 + 16 → 64 with its ReLU, then conv2 64 → 16 with the residual),
               inference: its "fwd" pass only
  conv3x3_conv1, conv3x3_conv2
               the same settings for one of the block's two convolutions alone
  linear       linear.triton.TILE_ELEMS, BLOCK_ROWS, BLOCK_COLUMNS, NUM_WARPS: a level-0 Swin
               block's [layer norm + qkv] then [projection + residual], bf16 autocast, inference
  mlp          mlp.triton.LAUNCH's half-precision entry for level 0 (tokens a program, hidden
               units a chunk, warps, stages): [layer norm + MLP + residual] on the float32
               stream, bf16 autocast, inference

Every configuration's output (forward) and gradients are compared with those of the shipped
one (``rel_diff``: max |difference| / max |shipped|); a configuration that fails to compile or
run is a row with its error. The objective is the median of CUDA-graph replays (``graph_ms``:
the GPU's time alone; the host's launch path, ≈ 0.25 ms for the window op with autograd on,
would otherwise hide a 0.07 ms kernel); the ``do_bench`` median (``ms``) is kept beside it.
Results: ``tune.json`` and ``tune.md`` in ``--out``.

    python -m bench.tune --out DIR [--kernels window_fwd,row] [--budget-s 60] [--rounds 1]
                         [--objective fwd]   # minimise the forward's time (row, sinkhorn)
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Optional

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

import aau_kernels as ak
from aau_kernels.conv3x3 import triton as conv_triton
from aau_kernels.linear import triton as linear_triton
from aau_kernels.matmul_common import dot_width
from aau_kernels.mlp import triton as mlp_triton
from aau_kernels.row_attention import triton as row_triton
from aau_kernels.sinkhorn import triton as sinkhorn_triton
from aau_kernels.window_attention import triton as window_triton
from bench import common
from bench import conv3x3 as conv_bench
from bench import linear as linear_bench
from bench import mlp as mlp_bench
from bench import row_attention as row_bench
from bench import sinkhorn as sinkhorn_bench
from bench import window_attention as window_bench

KERNELS = ("window_fwd", "window_bwd", "row", "sinkhorn", "conv3x3", "conv3x3_conv1", "conv3x3_conv2", "linear",
           "mlp")
COLUMNS = ["kernel", "config", "shipped", "fwd graph_ms", "fwd+bwd graph_ms", "× shipped", "fwd ms", "fwd+bwd ms",
           "rel_diff", "first_s", "fwd peak_mb", "fwd+bwd peak_mb", "error"]


# ---- the ops at the model's shapes: (closures by pass, setting context for a config) --------

def window_case(kernel: str):
    b, h, w, heads = window_bench.SHAPES["s2l0"]
    d, m = window_bench.HEAD_DIM, window_bench.WINDOW
    gen = torch.Generator(device="cuda").manual_seed(0)
    packed = torch.randn(b, h, w, 3, heads, d, device="cuda", dtype=torch.bfloat16, generator=gen)
    q, k, v = (t.requires_grad_(True) for t in packed.unbind(3))
    table = torch.randn((2 * m - 1) ** 2, heads, device="cuda", generator=gen).requires_grad_(True)
    inputs = (q, k, v, table)
    grad = torch.randn(b, h, w, heads, d, device="cuda", dtype=torch.bfloat16, generator=gen)

    def fwd():
        return ak.window_attention(q, k, v, table, window=m, shift=m // 2, scale=d**-0.5, backend="triton")

    def fwdbwd():
        return torch.autograd.grad(fwd(), inputs, grad)

    name = "FORWARD" if kernel == "window_fwd" else "BACKWARD"
    shipped = dataclasses.asdict(getattr(window_triton, name))
    choices = {"maxnreg": [None, 168, 144, 128, 112, 96], "programs_per_sm": [1, 2, 4, 8, 16, 32, 64, 4096],
               "num_warps": [1, 2, 4, 8], "num_stages": [1, 2, 3, 4]}

    def setting(config):
        return common.patched(window_triton, **{name: window_triton.Launch(**config)})

    passes = {"fwd": fwd} if kernel == "window_fwd" else {"fwd+bwd": fwdbwd}
    return passes, shipped, choices, setting


def row_case():
    r, heads, w = row_bench.shape(2, 0)
    q, k, v, pq, pk = row_bench.make_inputs(r, heads, w)
    inputs = (q, k, v, pq, pk)
    grad = torch.randn_like(q)

    def fwd():
        return ak.row_attention(q, k, v, pq, pk, backend="triton")

    def fwdbwd():
        return torch.autograd.grad(fwd(), inputs, grad)

    block, warps, stages = row_triton.launch_config(torch.bfloat16, q.shape[-1])
    shipped = {"block": block, "num_warps": warps, "num_stages": stages,
               "backward_programs_per_sm": row_triton.BACKWARD_PROGRAMS_PER_SM,
               "diagonal_groups": row_triton.DIAGONAL_GROUPS}
    choices = {"block": [16, 32, 64], "num_warps": [1, 2, 4, 8], "num_stages": [1, 2, 3, 4],
               "backward_programs_per_sm": [2, 4, 8, 16], "diagonal_groups": [1, 2, 3, 4]}

    def setting(config):
        launch = (config["block"], config["num_warps"], config["num_stages"])
        return common.patched(row_triton, launch_config=lambda dtype, head_dim: launch,
                              BACKWARD_PROGRAMS_PER_SM=config["backward_programs_per_sm"],
                              DIAGONAL_GROUPS=config["diagonal_groups"])

    return {"fwd+bwd": fwdbwd, "fwd": fwd}, shipped, choices, setting


def sinkhorn_case():
    _, r, n, m = sinkhorn_bench.DENSE
    scores, phi, grad = sinkhorn_bench.inputs(r, n, m, "lower")
    closures = sinkhorn_bench.passes(lambda s, p: ak.sinkhorn(s, p, iters=10, backend="triton"), scores, phi, grad)
    shipped = {"strip_elems": sinkhorn_triton.STRIP_ELEMS, "elems_per_thread": sinkhorn_triton.ELEMS_PER_THREAD,
               "strip_stages": sinkhorn_triton.STRIP_STAGES, "score_tile": list(sinkhorn_triton.SCORE_TILE),
               "forward_programs_per_sm": sinkhorn_triton.FORWARD_PROGRAMS_PER_SM}
    choices = {"strip_stages": [1, 2, 3], "strip_elems": [2048, 4096, 8192, 16384], "elems_per_thread": [4, 8, 16, 32],
               "score_tile": [[16, 128], [32, 128], [64, 64], [32, 256], [64, 128]],
               "forward_programs_per_sm": [1, 2, 4, 8, 16]}

    def setting(config):
        return common.patched(sinkhorn_triton, STRIP_ELEMS=config["strip_elems"], ELEMS_PER_THREAD=config["elems_per_thread"],
                       STRIP_STAGES=config["strip_stages"], SCORE_TILE=tuple(config["score_tile"]),
                       FORWARD_PROGRAMS_PER_SM=config["forward_programs_per_sm"])

    return {"fwd+bwd": closures["fwd+bwd"], "fwd": closures["fwd"]}, shipped, choices, setting


def conv3x3_case(layers=("block conv1", "block conv2")):
    """bench.conv3x3's ``layers`` (by name) one after the other, each on its own inputs."""
    calls = []
    for seed, (name, lead_c, c, o, epilogue, _) in enumerate(layer for layer in conv_bench.LAYERS
                                                            if layer[0] in layers):
        x, weight, bias, residual, lead = conv_bench.case(lead_c, c, o, epilogue, seed=seed)
        calls.append((x, *conv_bench.prepared("triton", weight, bias, x.dtype), residual, lead, epilogue))

    @torch.no_grad()
    def run():
        return [conv_bench.run("triton", *call) for call in calls]

    shipped = {"block_pixels": conv_triton.BLOCK_PIXELS, "num_warps": conv_triton.NUM_WARPS,
               "stages": conv_triton.stages(calls[0][0].shape[1])}
    choices = {"block_pixels": [32, 64, 128, 256], "num_warps": [2, 4, 8], "stages": [1, 2, 3, 4]}

    def setting(config):
        return common.patched(conv_triton, BLOCK_PIXELS=config["block_pixels"], NUM_WARPS=config["num_warps"],
                              STAGES=config["stages"], MASKED_CHANNEL_STAGES=config["stages"])

    return {"fwd": run}, shipped, choices, setting


def linear_case():
    qkv = linear_bench.case(0, linear_bench.EMBED, 3 * linear_bench.EMBED, norm=True, bias=True, residual=False)
    proj = linear_bench.case(0, linear_bench.EMBED, linear_bench.EMBED, norm=False, bias=True, residual=True, seed=1)

    @torch.no_grad()
    def block():
        with torch.autocast("cuda", dtype=torch.bfloat16):
            return tuple(linear_bench.run("triton", *tensors) for tensors in (qkv, proj))

    names = ("tile_elems", "block_rows", "block_columns", "num_warps")
    shipped = {name: getattr(linear_triton, name.upper()) for name in names}
    choices = {"tile_elems": [4096, 8192, 16384, 32768], "block_rows": [32, 64, 128, 256],
               "block_columns": [16, 32, 64, 128], "num_warps": [2, 4, 8]}

    def setting(config):
        return common.patched(linear_triton, **{name.upper(): value for name, value in config.items()})

    return {"fwd": block}, shipped, choices, setting


def mlp_case():
    spec = next(s for s in mlp_bench.specs() if s["preset"] == "base" and s["level"] == 0)
    _, w1, b1, w2, b2, stream = mlp_bench.case(spec)
    gen = torch.Generator(device=stream.device).manual_seed(1)
    norm_weight = 1 + 0.1 * torch.randn(spec["c"], device=stream.device, generator=gen)
    norm_bias = 0.1 * torch.randn(spec["c"], device=stream.device, generator=gen)

    @torch.no_grad()
    def block():
        with torch.autocast("cuda", dtype=torch.bfloat16):
            return ak.mlp(stream, w1, b1, w2, b2, norm_weight=norm_weight, norm_bias=norm_bias, residual=stream,
                          backend="triton")

    level0, *wider = mlp_triton.LAUNCH["half"]
    if level0[0] < dot_width(spec["c"]):
        raise RuntimeError(f"mlp.triton.LAUNCH's first half-precision entry ({level0}) does not serve level 0 "
                           f"({spec['c']} channels)")
    names = ("block_m", "block_h", "num_warps", "num_stages")
    shipped = dict(zip(names, level0[1:]))
    choices = {"block_m": [32, 64, 128, 256], "block_h": [16, 32, 64, 128], "num_warps": [2, 4, 8],
               "num_stages": [1, 2, 3]}

    def setting(config):
        entry = (level0[0], *(config[name] for name in names))
        return common.patched(mlp_triton, LAUNCH={**mlp_triton.LAUNCH, "half": (entry, *wider)})

    return {"fwd": block}, shipped, choices, setting


CASES = {"row": row_case, "sinkhorn": sinkhorn_case, "conv3x3": conv3x3_case,
         "conv3x3_conv1": lambda: conv3x3_case(("block conv1",)), "conv3x3_conv2": lambda: conv3x3_case(("block conv2",)),
         "linear": linear_case, "mlp": mlp_case}


# ---- search ----------------------------------------------------------------------------------

def flat(result):
    """The tensors of an op's result, detached, as float32."""
    tensors = result if isinstance(result, (tuple, list)) else (result,)
    return [t.detach().float() for t in tensors if t is not None]


def rel_diff(got, want) -> float:
    """max |got − want| / max |want| over want's finite entries; inf unless the infinite entries
    (a masked Sinkhorn's log-plan) agree exactly."""
    worst = 0.0
    for g, w in zip(got, want):
        finite = torch.isfinite(w)
        if not torch.equal(g[~finite], w[~finite]):
            return math.inf
        g, w = g[finite], w[finite]
        if w.numel():
            diff = ((g - w).abs().max() / w.abs().max().clamp_min(1e-30)).item()
            if math.isnan(diff):
                return math.inf
            worst = max(worst, diff)
    return worst


def evaluate(passes: dict, setting, config: dict, expected) -> dict:
    """Time every pass under ``config``; the first pass is the objective."""
    row = {"config": config}
    try:
        with setting(config):
            first = next(iter(passes.values()))
            started = time.perf_counter()
            row["rel_diff"] = rel_diff(flat(first()), expected)
            row["first_s"] = time.perf_counter() - started
            for name, fn in passes.items():
                measured = common.measure_cuda(fn, warmup_ms=10, rep_ms=50, host_calls=0, graph=True)
                for key in ("ms", "graph_ms", "peak_mb"):
                    if key in measured:
                        row[f"{name} {key}"] = measured[key]
                if "graph_ms" not in measured:  # untimed on the GPU alone: never the objective's best
                    row["error"] = f"{name}: CUDA-graph capture failed: {measured.get('graph_error', '')}"
    except Exception as err:  # noqa: BLE001 - a configuration that cannot run is a result
        torch.cuda.synchronize()
        torch.cuda.empty_cache()
        row["error"] = common.error_text(err)
    return row


def objective(row: dict, name: str) -> float:
    ms = row.get(f"{name} graph_ms")
    return ms if ms is not None and row.get("rel_diff", math.inf) < 0.05 else math.inf


def coordinate_search(shipped: dict, choices: dict, cost, rounds: int, out_of_time) -> dict:
    """The best configuration found from ``shipped``, one parameter at a time: every value of
    a parameter with the best of the others so far, ``rounds`` passes over the parameters,
    no new configuration once ``out_of_time()``. ``cost(config)`` is called once per
    configuration (lower is better; ties keep the earlier best)."""
    costs = {}

    def cached(config):
        key = repr(sorted(config.items()))
        if key not in costs:
            costs[key] = cost(config)
        return costs[key]

    best = dict(shipped)
    cached(best)
    for _ in range(rounds):
        for param, values in choices.items():
            for value in values:
                if out_of_time():
                    return best
                candidate = {**best, param: value}
                if cached(candidate) < cached(best):
                    best = candidate
    return best


def objective_first(passes: dict, name: Optional[str]) -> dict:
    """``passes`` with the pass to minimise first (``name``; None keeps the kernel's own)."""
    if name is None:
        return passes
    if name not in passes:
        raise ValueError(f"no pass {name!r} to minimise here (passes: {', '.join(passes)})")
    return {name: passes[name], **passes}


def search(kernel: str, rounds: int, budget_s: float, results: common.ResultFile,
           objective_pass: Optional[str] = None) -> None:
    if kernel.startswith("window"):
        passes, shipped, choices, setting = window_case(kernel)
    else:
        passes, shipped, choices, setting = CASES[kernel]()
    passes = objective_first(passes, objective_pass)
    target = next(iter(passes))
    expected = flat(passes[target]())
    start = time.perf_counter()
    shipped_ms = []

    def cost(config):
        row = evaluate(passes, setting, config, expected)
        row.update(kernel=kernel, shipped=config == shipped)
        if row["shipped"] and f"{target} graph_ms" in row:
            shipped_ms.append(row[f"{target} graph_ms"])
        if shipped_ms and row.get(f"{target} graph_ms"):
            row["× shipped"] = shipped_ms[0] / row[f"{target} graph_ms"]
        results.add(row)
        if row["shipped"] and objective(row, target) == math.inf:
            raise RuntimeError(f"{kernel}: the shipped configuration could not be timed ({row.get('error', '')}), "
                               "so no other can be compared with it")
        return objective(row, target)

    coordinate_search(shipped, choices, cost, rounds, lambda: time.perf_counter() - start > budget_s)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=common.RESULTS)
    parser.add_argument("--kernels", default=",".join(KERNELS), help=",".join(KERNELS))
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--budget-s", type=float, default=90, help="per kernel; no new config after it")
    parser.add_argument("--objective", default=None,
                        help="the pass whose graph time is minimised (row, sinkhorn: fwd or fwd+bwd; default fwd+bwd)")
    args = parser.parse_args(argv)
    kernels = args.kernels.split(",")
    unknown = set(kernels) - set(KERNELS)
    if unknown:
        parser.error(f"unknown kernels {sorted(unknown)} (choose from {', '.join(KERNELS)})")
    if not torch.cuda.is_available():
        sys.exit("bench.tune needs a CUDA GPU")
    results = common.ResultFile("tune", COLUMNS, args.out, notes="\n\n".join(__doc__.split("\n\n")[1:4]))
    for kernel in kernels:
        search(kernel, args.rounds, args.budget_s, results, args.objective)


if __name__ == "__main__":
    main()
