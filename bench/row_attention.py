"""Row cross-attention with position terms, and row_logits, at the model's shapes (GPU, bf16).

    python -m bench.row_attention [--out DIR] [--strides 2] [--levels 0] [--impls ours,sdpa]
                                  [--passes fwdbwd] [--ops attention] [--competitor-shapes 2:0]

Shapes: a 960×540 pair, batch 1, at attention stride s and level ℓ: R = ⌈540/s⌉₈ / 2^ℓ rows,
heads = 3·2^ℓ, W = ⌈960/s⌉₈ / 2^ℓ, d = 16, tables P = W (q, k, v strided views of one packed
projection, as the model passes them).

row_attention implementations:
- ``ours``: the Triton backend;
- ``eager``: the reference (STTR-style: tables gathered to [heads, W, W, d], three einsums);
- ``compile``: the reference under ``torch.compile`` (only at --competitor-shapes);
- ``flex``: FlexAttention with c2p = Q·pkᵀ, p2c = K·pqᵀ precomputed ([R, heads, W, 2W−1]
  each) and gathered in ``score_mod`` (only at --competitor-shapes; stride 1 runs in a child
  process because a failure there can be an illegal memory access that kills the context);
- ``sdpa``: ``F.scaled_dot_product_attention`` without position terms: a lower bound, NOT
  the same function;
- ``ours_t64``: ours with 64-wide tiles (8 warps) instead of its 32 (only at
  --competitor-shapes): the wider tiles reuse K/V twice as much but spill in the query-side
  backward (bench/NOTES.md); 32 won on the H200, this keeps the answer checkable per card.
row_logits (mask "lower", level 0 only, as the model calls it): ``ours`` and ``eager``.

"fwd" is the forward with inputs that require grad (what training runs); "fwdbwd" adds the
gradients of every input (``--autograd-caller-thread``: every backward on the calling thread,
without the autograd engine's hand-off to its CUDA thread). Times are medians of ``do_bench``;
peak extra memory is over the inputs. TFLOP/s counts useful multiply-adds ×2 over the
N = R·heads·Wq·Wk query–key pairs that are kept: with the position terms the forward has four
length-d dot products per pair (q·k, q·pk, pq·k, p·v: 8d·N) and the backward eight (dP, dV,
dQ ×2, dK ×2, dpk, dpq: 16d·N);
plain attention (sdpa) 4d·N and 8d·N; row_logits three (6d·N) and six (12d·N) with N the
pairs j ≤ i. Recomputation in the backward is not counted. ``rel_err``: the forward output's
largest error over the first rows against the float64 reference, relative to its largest value
(sdpa against the reference with zero tables); ``first_s``: that first call (JIT, compile).
Before any timing, ``--compile-workers`` child processes build the compile and flex
competitors in parallel (one per shape and implementation, within ``--compile-budget-s``), so
that the timed process finds them in Inductor's on-disk caches (``first_s`` is then a load
time); each of their timed specs starts from a reset Dynamo cache (the recompile limit).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

import aau_kernels as ak
from aau_kernels.row_attention import reference, triton as row_triton
from bench.common import add_build_options, build_in_parallel, error_text, patched, try_measure, write_results

D = 16
HEIGHT, WIDTH = 540, 960
IMPLS = ("ours", "eager", "compile", "flex", "sdpa", "ours_t64")
COMPETITOR_ONLY = ("compile", "flex", "ours_t64")  # run at --competitor-shapes only
COLUMNS = ["op", "shape", "impl", "pass", "ms", "host_ms", "graph_ms", "peak_mb", "tflops", "x_ours", "rel_err", "first_s", "error"]


def shape(stride: int, level: int) -> tuple[int, int, int]:
    """(R, heads, W) of the cross-attention at this stride and level."""
    def padded(n):
        return -(-(-(-n // stride)) // 8) * 8

    return padded(HEIGHT) >> level, 3 << level, padded(WIDTH) >> level


def make_inputs(r: int, heads: int, w: int, seed: int = 0):
    """q, k, v: views of a packed [R, W, 3, heads, d] projection; tables [heads, 2W−1, d]."""
    gen = torch.Generator(device="cuda").manual_seed(seed)
    packed = torch.randn(r, w, 3, heads, D, device="cuda", dtype=torch.bfloat16, generator=gen)
    q, k, v = (t.transpose(1, 2) for t in packed.unbind(2))
    pq, pk = (0.5 * torch.randn(heads, 2 * w - 1, D, device="cuda", dtype=torch.bfloat16, generator=gen)
              for _ in range(2))
    return [t.requires_grad_(True) for t in (q, k, v, pq, pk)]


def flex_row_attention(q, k, v, pq, pk):
    """Equivalent row attention through FlexAttention: c2p/p2c precomputed, gathered per score."""
    from torch.nn.attention.flex_attention import flex_attention

    scale = q.shape[-1] ** -0.5
    p = (pq.shape[1] + 1) // 2
    c2p = torch.einsum("rhid,hod->rhio", q, pk)  # q_i · pk[o]
    p2c = torch.einsum("rhjd,hod->rhjo", k, pq)  # pq[o] · k_j

    def score_mod(score, b, h, qi, kj):
        return score + scale * (c2p[b, h, qi, kj - qi + p - 1] + p2c[b, h, kj, qi - kj + p - 1])

    return flex_attention(q, k, v, score_mod=score_mod, scale=scale)


def attention_fns(impl: str):
    """(callable on (q, k, v, pq, pk), the subset of inputs it uses)."""
    if impl in ("ours", "ours_t64"):
        return lambda *t: ak.row_attention(*t, backend="triton"), slice(0, 5)
    if impl == "eager":
        return lambda q, k, v, pq, pk: reference.row_attention(
            q, k, v, pq, pk, scale=D**-0.5, kv_len=None, mask=None), slice(0, 5)
    if impl == "compile":
        compiled = torch.compile(reference.row_attention, dynamic=False)
        return lambda q, k, v, pq, pk: compiled(q, k, v, pq, pk, scale=D**-0.5, kv_len=None, mask=None), slice(0, 5)
    if impl == "flex":
        return torch.compile(flex_row_attention, dynamic=False), slice(0, 5)
    if impl == "sdpa":
        return lambda q, k, v: F.scaled_dot_product_attention(q, k, v), slice(0, 3)
    raise ValueError(impl)


def logits_fns(impl: str):
    if impl == "ours":
        return lambda q, k, pq, pk: ak.row_logits(q, k, pq, pk, mask="lower", backend="triton")
    return lambda q, k, pq, pk: reference.row_logits(q, k, pq, pk, scale=D**-0.5, kv_len=None, mask="lower")


def measure(fn, inputs, passes: str, caller_thread: bool = False) -> dict:
    """fwd: the forward on grad-requiring inputs; fwdbwd: forward + gradients of all inputs, the
    backward on the autograd engine's CUDA thread or (``caller_thread``) on the calling one."""
    if passes == "fwd":
        return try_measure(lambda: fn(*inputs), graph=True)
    grad = []  # made on the first call, inside try_measure: a failing forward is a result too

    def step():
        out = fn(*inputs)
        if not grad:
            grad.append(torch.randn_like(out))
        with torch.autograd.set_multithreading_enabled(not caller_thread):
            return torch.autograd.grad(out, inputs, grad[0])

    return try_measure(step, graph=True)


def flops(op: str, impl: str, passes: str, r: int, heads: int, w: int) -> float:
    if op == "row_logits":
        per_pair, pairs = (6 if passes == "fwd" else 18), r * heads * w * (w + 1) / 2
    else:
        per_pair, pairs = ((4 if passes == "fwd" else 12) if impl == "sdpa" else (8 if passes == "fwd" else 24)), r * heads * w * w
    return per_pair * D * pairs


CHECK_ROWS = 4  # rows compared with the float64 reference (rows are independent)


def relative_error(op: str, impl: str, fn, tensors) -> float:
    """max |out − ref| / max |ref| over the first CHECK_ROWS rows, ref the float64 reference
    (for sdpa: the reference with zero position tables, i.e. plain attention). The call runs
    with grad enabled, as the timed forward does, so that compiled functions build one graph."""
    q, k, v, pq, pk = tensors
    if op == "row_logits":
        out = fn(q, k, pq, pk)[:CHECK_ROWS].detach().double()
        ref = reference.row_logits(*(t[:CHECK_ROWS].double() for t in (q, k)), pq.double(), pk.double(),
                                   scale=D**-0.5, kv_len=None, mask="lower")
        finite = torch.isfinite(ref)
        if not torch.equal(finite, torch.isfinite(out)):
            return float("inf")  # −inf where the mask is not, or the reverse
        return ((out - ref)[finite].abs().max() / ref[finite].abs().max()).item()
    out = (fn(q, k, v) if impl == "sdpa" else fn(q, k, v, pq, pk))[:CHECK_ROWS].detach().double()
    if impl == "sdpa":
        pq, pk = torch.zeros_like(pq), torch.zeros_like(pk)
    ref = reference.row_attention(*(t[:CHECK_ROWS].double() for t in (q, k, v)), pq.double(), pk.double(),
                                  scale=D**-0.5, kv_len=None, mask=None)
    return ((out - ref).abs().max() / ref.abs().max()).item()


def forced_launch(block: int, num_warps: int, num_stages: int = 2):
    """Our kernels launch with this tile width, warps and stages inside this block."""
    return patched(row_triton, launch_config=lambda dtype, head_dim: (block, num_warps, num_stages))


def run_one(spec: dict) -> dict:
    """Measure one (op, stride, level, impl, pass) in this process."""
    with forced_launch(64, 8) if spec["impl"] == "ours_t64" else contextlib.nullcontext():
        return _measure_spec(spec)


def _spec_inputs(spec: dict):
    """(function, its inputs, all five tensors) of one spec."""
    r, heads, w = shape(spec["stride"], spec["level"])
    tensors = make_inputs(r, heads, w)
    if spec["op"] == "row_attention":
        fn, used = attention_fns(spec["impl"])
        return fn, tensors[used], tensors
    return logits_fns(spec["impl"]), [tensors[i] for i in (0, 1, 3, 4)], tensors


def warm_spec(spec: dict) -> None:
    """Call a spec's function once (and its backward for fwdbwd), untimed: a --warm child that
    leaves torch.compile's build in Inductor's on-disk caches."""
    fn, inputs, _ = _spec_inputs(spec)
    out = fn(*inputs)
    if spec["pass"] == "fwdbwd":
        torch.autograd.grad(out, inputs, torch.randn_like(out))
    torch.cuda.synchronize()


def warm_compiled(specs: list[dict], workers: int, budget_s: float) -> None:
    """Build every torch.compile competitor of ``specs`` in ``workers`` parallel child processes
    first, within ``budget_s`` seconds, one per (op, stride, level, impl), with its backward
    where a fwdbwd spec needs it."""
    jobs = {}
    for spec in specs:
        if spec["impl"] in ("compile", "flex"):
            key = (spec["op"], spec["stride"], spec["level"], spec["impl"])
            if key not in jobs or spec["pass"] == "fwdbwd":
                jobs[key] = spec
    if not jobs or workers < 1:
        return
    build_in_parallel([[sys.executable, "-m", "bench.row_attention", "--warm", json.dumps(spec)] for spec in jobs.values()],
                      workers, budget_s, "the compile and flex competitors")


def _measure_spec(spec: dict) -> dict:
    if spec["impl"] in ("compile", "flex"):
        torch._dynamo.reset()  # static graphs of many shapes would pass Dynamo's recompile limit
    fn, inputs, tensors = _spec_inputs(spec)
    started = time.perf_counter()
    try:  # the first call (Triton JIT, torch.compile) happens here, outside the timings
        check = {"rel_err": relative_error(spec["op"], spec["impl"], fn, tensors)}
    except Exception as err:  # noqa: BLE001 - a failing forward is a result
        torch.cuda.empty_cache()
        return {"error": error_text(err), "wall_s": time.perf_counter() - started}
    check["first_s"] = time.perf_counter() - started
    result = measure(fn, inputs, spec["pass"], spec.get("caller_thread", False))
    result.update(check, wall_s=time.perf_counter() - started)
    return result


def run_isolated(spec: dict, timeout: float = 240.0) -> dict:
    """run_one in a child process: a sticky CUDA error there cannot end this benchmark."""
    try:
        done = subprocess.run([sys.executable, "-m", "bench.row_attention", "--child", json.dumps(spec)],
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if lines:
        return json.loads(lines[-1])
    tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
    return {"error": f"child exited {done.returncode}: {tail[:200]}"}


def build_specs(strides, levels, impls, passes, ops, competitors, caller_thread=False) -> list[dict]:
    """One spec per timed (op, stride, level, impl, pass): the COMPETITOR_ONLY implementations
    only at the (stride, level) pairs in ``competitors``, row_logits at level 0 only."""
    specs = []
    for stride in strides:
        for level in levels:
            if "attention" in ops:
                for impl in impls:
                    if impl in COMPETITOR_ONLY and (stride, level) not in competitors:
                        continue
                    specs += [dict(op="row_attention", stride=stride, level=level, impl=impl, **{"pass": p})
                              for p in passes]
            if "logits" in ops and level == 0:
                for impl in ("ours", "eager"):
                    if impl in impls:
                        specs += [dict(op="row_logits", stride=stride, level=0, impl=impl, **{"pass": p}) for p in passes]
    return [dict(s, caller_thread=True) for s in specs] if caller_thread else specs


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=None, help="result directory (default bench/results)")
    parser.add_argument("--strides", default="2,3,1")
    parser.add_argument("--levels", default="0,1,2,3")
    parser.add_argument("--impls", default=",".join(IMPLS))
    parser.add_argument("--passes", default="fwd,fwdbwd")
    parser.add_argument("--ops", default="attention,logits")
    parser.add_argument("--autograd-caller-thread", action="store_true",
                        help="fwdbwd: run every backward on the calling thread, without the autograd engine's "
                             "hand-off to its CUDA thread (≈ 0.5 ms a call on the device hosts, bench/NOTES.md)")
    parser.add_argument("--competitor-shapes", default="2:0,1:0",
                        help="stride:level pairs where compile and flex run")
    add_build_options(parser, "the compile and flex competitors", budget_s=300)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(run_one(json.loads(args.child))))
        return
    if args.warm:
        warm_spec(json.loads(args.warm))
        return

    started = time.perf_counter()
    strides = [int(s) for s in args.strides.split(",")]
    levels = [int(s) for s in args.levels.split(",")]
    impls = args.impls.split(",")
    passes = args.passes.split(",")
    competitors = {tuple(int(x) for x in s.split(":")) for s in args.competitor_shapes.split(",") if s}
    specs = build_specs(strides, levels, impls, passes, args.ops.split(","), competitors, args.autograd_caller_thread)

    warm_compiled(specs, args.compile_workers, args.compile_budget_s)
    rows = []
    for spec in specs:
        isolate = spec["impl"] == "flex" and spec["stride"] == 1
        result = run_isolated(spec) if isolate else run_one(spec)
        r, heads, w = shape(spec["stride"], spec["level"])
        row = dict(spec, shape=f"s{spec['stride']} L{spec['level']} {r}×{heads}×{w}", R=r, heads=heads, W=w, **result)
        if "ms" in result:
            row["tflops"] = flops(spec["op"], spec["impl"], spec["pass"], r, heads, w) / (result["ms"] * 1e9)
        rows.append(row)
        write_results("row_attention", rows, COLUMNS, args.out, "partial: run in progress")
        print(f"{row['op']:13s} {row['shape']:22s} {row['impl']:8s} {row['pass']:7s} "
              f"{row.get('ms', float('nan')):9.3f} ms {row.get('peak_mb', float('nan')):9.1f} MB "
              f"rel err {row.get('rel_err', float('nan')):.1e} {row.get('error', '')}", flush=True)

    ours = {(r["op"], r["shape"], r["pass"]): r["ms"] for r in rows if r["impl"] == "ours" and "ms" in r}
    for row in rows:
        key = (row["op"], row["shape"], row["pass"])
        if "ms" in row and key in ours:
            row["x_ours"] = row["ms"] / ours[key]  # > 1: ours is faster
    summary = targets(rows)
    notes = ("x_ours = time / time of ours at the same shape and pass (> 1: ours is faster). "
             "sdpa has no position terms: a lower bound, not the same function. TFLOP/s: see the "
             "docstring of bench/row_attention.py for what is counted.\n\n" + "\n".join(summary))
    path = write_results("row_attention", rows, COLUMNS, args.out, notes)
    print(f"\nwrote {path} in {time.perf_counter() - started:.0f} s\n")
    short = [r for r in rows if r["level"] == 0]
    print("| op | shape | impl | pass | ms | peak MB | x_ours | error |\n|---|---|---|---|---|---|---|---|")
    for r in short:
        print(f"| {r['op']} | {r['shape']} | {r['impl']} | {r['pass']} | {r.get('ms', float('nan')):.3f} | "
              f"{r.get('peak_mb', float('nan')):.0f} | {r.get('x_ours', float('nan')):.2f} | {r.get('error', '')[:60]} |")
    print("\n" + "\n".join(summary))


def targets(rows: list[dict]) -> list[str]:
    """The issue's targets, checked on this run's rows."""
    def find(stride, impl, p, op="row_attention"):
        for r in rows:
            if (r["op"], r["stride"], r["level"], r["impl"], r["pass"]) == (op, stride, 0, impl, p) and "ms" in r:
                return r
        return None

    lines = []
    ours = find(2, "ours", "fwdbwd")
    if ours:
        equivalent = [r for r in (find(2, i, "fwdbwd") for i in ("eager", "compile", "flex")) if r]
        if equivalent:
            best = min(equivalent, key=lambda r: r["ms"])
            ratio = best["ms"] / ours["ms"]
            lines.append(f"target s2 L0 fwd+bwd >= 3x the fastest equivalent ({best['impl']} {best['ms']:.3f} ms): "
                         f"ours {ours['ms']:.3f} ms, {ratio:.2f}x -> {'met' if ratio >= 3 else 'NOT met'}")
        sdpa = find(2, "sdpa", "fwdbwd")
        if sdpa:
            ratio = ours["ms"] / sdpa["ms"]
            lines.append(f"target s2 L0 fwd+bwd within 2x of plain SDPA ({sdpa['ms']:.3f} ms): ours/sdpa = "
                         f"{ratio:.2f} -> {'met' if ratio <= 2 else 'NOT met'}")
        wide = find(2, "ours_t64", "fwdbwd")
        if wide:
            better = "64" if wide["ms"] < ours["ms"] else "32"
            lines.append(f"tile width at s2 L0 fwd+bwd: 32-wide {ours['ms']:.3f} ms, 64-wide {wide['ms']:.3f} ms "
                         f"-> {better}-wide is faster")
    s1 = find(1, "ours", "fwdbwd")
    if s1:
        lines.append(f"target s1 L0 fwd+bwd peak extra < 1 GB: {s1['peak_mb']:.0f} MB -> "
                     f"{'met' if s1['peak_mb'] < 1024 else 'NOT met'}")
    return lines


if __name__ == "__main__":
    main()
