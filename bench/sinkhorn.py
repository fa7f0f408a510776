"""Benchmark: batched log-domain Sinkhorn (SPEC §1.3) on the model's shapes, one GPU.

Rows × n × m from the model at 960×540 (strides 3, 2, 1): 180×320², 270×480², 540×960²,
10 iterations, float32 scores N(0, 3²) with the model's lower-triangular −inf mask (j > i),
plus a dense 270×480² case. Competitors: the eager reference (``torch`` backend), the same
reference under ``torch.compile``, and the Triton backend.

``fwd`` is the training forward (inputs require grad, so eager and compiled save what their
backward needs); ``fwd+bwd`` adds ``torch.autograd.grad`` of ``<log T, G>`` w.r.t. scores and
phi. Peak extra memory is the allocator's peak during one call (outputs and gradients
included, inputs and G excluded), and ``peak/S`` that peak over the size of the score tensor.
``max dT`` is the largest difference of the plan exp(log T) from the eager reference;
``1st call s`` the first call of each implementation (Triton JIT, torch.compile).

Floors (bytes that any implementation must move, dense; the mask would halve the reads):
forward ``iters·|S| + |T|`` (one read of the scores per iteration, log T written once);
backward ``iters·|S| + |G| + |dS|``. ``GB/s`` is floor bytes / time; ``%copy`` compares it
with the device-to-device copy bandwidth measured here.

Run from the repository root: ``python -m bench.sinkhorn --out DIR`` (~3 minutes on an H100).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

import aau_kernels as ak
from aau_kernels.sinkhorn import reference
from bench.common import markdown_table, try_measure, write_results

SHAPES = [("s3", 180, 320, 320), ("s2", 270, 480, 480), ("s1", 540, 960, 960)]
DENSE = ("s2", 270, 480, 480)
COLUMNS = ["case", "R×n×m", "mask", "pass", "impl", "ms", "host_ms", "peak_mb", "peak/S", "GB/s", "%copy",
           "×eager", "×compile", "max dT", "1st call s", "error"]


def copy_bandwidth() -> float:
    """Device-to-device copy, bytes read + written per second (GB/s)."""
    import triton.testing

    x = torch.empty(2**28, device="cuda")  # 1 GiB
    y = torch.empty_like(x)
    ms = triton.testing.do_bench(lambda: y.copy_(x), warmup=25, rep=100, return_mode="median")
    del x, y
    torch.cuda.empty_cache()
    return 2 * 2**30 / (ms * 1e-3) / 1e9


def inputs(r, n, m, mask, seed=0):
    g = torch.Generator(device="cuda").manual_seed(seed)
    scores = torch.randn(r, n, m, device="cuda", generator=g) * 3.0
    if mask == "lower":
        keep = torch.ones(n, m, dtype=torch.bool, device="cuda").tril()
        scores = scores.masked_fill(~keep, float("-inf"))
    phi = torch.tensor(0.5, device="cuda")
    grad = torch.randn(r, n + 1, m + 1, device="cuda", generator=g)
    return scores.requires_grad_(True), phi.requires_grad_(True), grad


def passes(fn, scores, phi, grad):
    """The two timed closures: training forward, and forward + backward."""
    def forward():
        return fn(scores, phi)

    def forward_backward():
        return torch.autograd.grad(fn(scores, phi), (scores, phi), grad)

    return {"fwd": forward, "fwd+bwd": forward_backward}


def bench_case(case, r, n, m, mask, iters, copy_gbps, with_compile):
    scores, phi, grad = inputs(r, n, m, mask)
    s_bytes = scores.numel() * scores.element_size()
    t_bytes = r * (n + 1) * (m + 1) * 4
    floor = {"fwd": iters * s_bytes + t_bytes}
    floor["fwd+bwd"] = floor["fwd"] + iters * s_bytes + t_bytes + s_bytes  # + read G, write dS

    impls = {
        "triton": lambda s, p: ak.sinkhorn(s, p, iters=iters, backend="triton"),
        "eager": lambda s, p: reference.sinkhorn(s, p, iters=iters),
    }
    if with_compile:
        impls["compile"] = torch.compile(lambda s, p: reference.sinkhorn(s, p, iters=iters),
                                         fullgraph=True, dynamic=False)

    with torch.no_grad():
        expected = reference.sinkhorn(scores, phi, iters=iters).exp()
    rows = []
    for impl, fn in impls.items():
        start = time.perf_counter()
        try:  # the first call (JIT / torch.compile), in grad mode as timed: one compiled graph
            err = (fn(scores, phi).detach().exp() - expected).abs().max().item()
        except Exception as exc:  # a failing competitor is a result
            err = None
            print(f"{case} {impl}: {type(exc).__name__}: {exc}".splitlines()[0][:300], flush=True)
        first_call_s = time.perf_counter() - start
        for name, closure in passes(fn, scores, phi, grad).items():
            result = try_measure(closure)
            row = {"case": case, "R×n×m": f"{r}×{n}×{m}", "mask": mask, "pass": name, "impl": impl,
                   "iters": iters, "score_mb": s_bytes / 2**20, "floor_bytes": floor[name], "max dT": err,
                   "1st call s": first_call_s}
            row.update(result)
            if "ms" in result:
                gbps = floor[name] / (result["ms"] * 1e-3) / 1e9
                row.update({"GB/s": gbps, "%copy": 100 * gbps / copy_gbps,
                            "peak/S": result["peak_mb"] / (s_bytes / 2**20)})
            rows.append(row)
            status = f"{row['ms']:.3f} ms" if "ms" in row else row["error"]
            print(f"{case} {mask:5s} {name:7s} {impl:7s} {status}", flush=True)
    del expected, scores, grad
    torch.cuda.empty_cache()
    return rows


def add_speedups(rows):
    by_key = {(r["case"], r["mask"], r["pass"], r["impl"]): r for r in rows}
    for row in rows:
        for other, col in (("eager", "×eager"), ("compile", "×compile")):
            base = by_key.get((row["case"], row["mask"], row["pass"], other))
            if base and isinstance(base.get("ms"), float) and isinstance(row.get("ms"), float):
                row[col] = base["ms"] / row["ms"]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="result directory (default bench/results)")
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile competitor")
    parser.add_argument("--no-dense", action="store_true", help="skip the dense 270×480² case")
    parser.add_argument("--shapes", default="s3,s2,s1", help="subset and order of the model shapes")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        sys.exit("bench/sinkhorn.py needs a CUDA device")

    start = time.perf_counter()
    copy_gbps = copy_bandwidth()
    print(f"device-to-device copy: {copy_gbps:.0f} GB/s", flush=True)
    by_name = {case: (case, r, n, m, "lower") for case, r, n, m in SHAPES}
    cases = [by_name[name] for name in args.shapes.split(",")]
    if not args.no_dense:
        cases.append(DENSE + ("dense",))
    notes = (f"Sinkhorn, {args.iters} iterations, float32, scores N(0, 3²); fwd = training forward. "
             f"Floor bytes: fwd iters·|S| + |T|, bwd iters·|S| + |G| + |dS| (dense); "
             f"copy bandwidth {copy_gbps:.0f} GB/s. peak/S: peak extra memory over the score tensor; "
             f"max dT: largest |exp(log T) − eager|.")
    rows = []
    for case, r, n, m, mask in cases:
        rows += bench_case(case, r, n, m, mask, args.iters, copy_gbps, not args.no_compile)
        add_speedups(rows)
        path = write_results("sinkhorn", rows, COLUMNS, args.out, notes)  # after every case: partial runs keep results
    print(markdown_table(rows, COLUMNS))
    print(f"wrote {path} after {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
