"""Window attention at the model's shapes (960×540, strides 2 and 3, every level), GPU.

Competitors, all computing SPEC §1.1 (pad, roll, region + validity mask, bias, crop):
  eager     the torch reference (aau_kernels/window_attention/reference.py)
  compiled  the same under torch.compile (a static graph per shape; ``--dynamic`` for one
            graph with dynamic shapes, which Inductor built 5× more slowly in a CPU test)
  sdpa      pad/roll/partition, then F.scaled_dot_product_attention with the bias and the
            mask folded into one float attn_mask in q's dtype, backend pinned to
            EFFICIENT_ATTENTION (the one that takes a float mask and returns its gradient)
  flex      pad/roll/partition, then FlexAttention whose score_mod gathers the table and the
            per-window mask; the whole function compiled
  triton    ours (aau_kernels.window_attention, backend="triton")

Per row: median ms (triton.testing.do_bench of eager calls: for a fast kernel, often the host's
launch path, see host_ms), graph_ms (CUDA-graph replays: the GPU's time alone), peak extra MB of
one call (outputs and gradients included), achieved GB/s and % of the copy rate at the bytes
floor (from ms, and from graph_ms), the first call's seconds (compilation, not in the timings),
the relative error against the float32 reference (of the output for fwd, of the four
gradients for fwd+bwd), and for ours the speedup over the fastest competitor (by ms; by
graph_ms only where every competitor was captured). Bytes floor: q, k, v read once and out
written once (fwd); plus dO read and dq, dk, dv written (fwd+bwd). Inputs are views of one
packed qkv tensor (the model's layout, ``--layout packed``) or three contiguous tensors;
gradients are taken with respect to q, k, v and the table. On the device hosts the autograd
engine's hand-off to its CUDA thread and back costs ≈ 0.5 ms a forward+backward for every
competitor (bench/NOTES.md, eighth run); ``--autograd-caller-thread`` times every
competitor's backward on the calling thread.

The compiled competitors (compiled, flex) are first built for every (shape, dtype) by
``--compile-workers`` child processes in parallel, untimed, within ``--compile-budget-s``, so
that the timed process's first calls find the builds in Inductor's on-disk caches (their
``first_s`` is then the cache's load time, not a build time). Each (shape, dtype) group starts
from a reset Dynamo cache: static graphs would otherwise pass its recompile limit, after which
Dynamo runs the function uncompiled without an error.

    python bench/window_attention.py   # everything; no new shape is started after --budget-s 120
    python bench/window_attention.py --shapes s2l0 --dtypes bf16 --competitors sdpa,triton
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import aau_kernels as ak  # noqa: E402
from aau_kernels.window_attention import reference  # noqa: E402
from bench import common  # noqa: E402

WINDOW, HEAD_DIM = 7, 16
# name -> (B, H, W, heads): the model's window-attention inputs at 960×540 (docs/design.md)
SHAPES = {
    "s2l0": (2, 272, 480, 3), "s2l1": (2, 136, 240, 6), "s2l2": (2, 68, 120, 12), "s2l3": (2, 34, 60, 24),
    "s3l0": (2, 184, 320, 3), "s3l1": (2, 92, 160, 6), "s3l2": (2, 46, 80, 12), "s3l3": (2, 23, 40, 24),
}
DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
COMPETITORS = ("triton", "sdpa", "eager", "flex", "compiled")  # timed in this order: long compiles last
COMPILED = ("flex", "compiled")
MODES = ("fwd", "fwd+bwd")


# ---- the partitioned formulation shared by the SDPA and FlexAttention competitors ----------

def window_mask(h: int, w: int, shift: int, device) -> torch.Tensor:
    """[nW, M², M²] bool: which keys each query of each window may see (SPEC §1.1 steps 1-3,
    padded queries see their whole window, as in the reference)."""
    m = WINDOW
    hp, wp = -(-h // m) * m, -(-w // m) * m
    valid = torch.zeros(hp, wp, dtype=torch.bool, device=device)
    valid[:h, :w] = True
    labels = torch.zeros(hp, wp, dtype=torch.long, device=device)
    if shift:
        valid = torch.roll(valid, (-shift, -shift), (0, 1))
        labels = reference.region_labels(hp, wp, m, shift, device)

    def windows(t):  # [Hp, Wp] -> [nW, M²]
        return t.view(hp // m, m, wp // m, m).transpose(1, 2).reshape(-1, m * m)

    valid, labels = windows(valid), windows(labels)
    allowed = valid[:, None, :] & (labels[:, :, None] == labels[:, None, :])
    return allowed | ~valid[:, :, None]


def partition(t: torch.Tensor, shift: int) -> torch.Tensor:
    """[B, H, W, heads, d] -> [B·nW, heads, M², d]: pad, roll by −shift, split into windows."""
    b, h, w, heads, d = t.shape
    m = WINDOW
    t = F.pad(t, (0, 0, 0, 0, 0, -w % m, 0, -h % m))
    if shift:
        t = torch.roll(t, (-shift, -shift), (1, 2))
    hp, wp = t.shape[1:3]
    t = t.view(b, hp // m, m, wp // m, m, heads, d).permute(0, 1, 3, 5, 2, 4, 6)
    return t.reshape(-1, heads, m * m, d)


def unpartition(t: torch.Tensor, b: int, h: int, w: int, shift: int) -> torch.Tensor:
    m = WINDOW
    hp, wp = -(-h // m) * m, -(-w // m) * m
    heads, d = t.shape[1], t.shape[3]
    t = t.view(b, hp // m, wp // m, heads, m, m, d).permute(0, 1, 4, 2, 5, 3, 6).reshape(b, hp, wp, heads, d)
    if shift:
        t = torch.roll(t, (shift, shift), (1, 2))
    return t[:, :h, :w]


def sdpa_window_attention(q, k, v, table, *, window, shift, scale):
    b, h, w = q.shape[:3]
    qw, kw, vw = (partition(t, shift) for t in (q, k, v))
    n_win = qw.shape[0] // b
    bias = table[reference.relative_position_index(window, q.device)].permute(2, 0, 1)  # [heads, M², M²]
    blocked = ~window_mask(h, w, shift, q.device)
    mask = torch.zeros(blocked.shape, dtype=q.dtype, device=q.device).masked_fill_(blocked, float("-inf"))
    attn_mask = (bias.to(q.dtype)[None, None] + mask[None, :, None]).expand(b, -1, -1, -1, -1)
    attn_mask = attn_mask.reshape(b * n_win, *attn_mask.shape[2:])
    with torch.nn.attention.sdpa_kernel(torch.nn.attention.SDPBackend.EFFICIENT_ATTENTION):
        out = F.scaled_dot_product_attention(qw, kw, vw, attn_mask=attn_mask, scale=scale)
    return unpartition(out, b, h, w, shift)


def flex_window_attention(q, k, v, table, *, window, shift, scale):
    from torch.nn.attention.flex_attention import flex_attention

    b, h, w = q.shape[:3]
    qw, kw, vw = (partition(t, shift) for t in (q, k, v))
    n_win = qw.shape[0] // b
    rel = reference.relative_position_index(window, q.device)
    blocked = ~window_mask(h, w, shift, q.device)

    def score_mod(score, batch, head, q_idx, kv_idx):
        biased = score + table[rel[q_idx, kv_idx], head].to(score.dtype)
        return torch.where(blocked[batch % n_win, q_idx, kv_idx], float("-inf"), biased)

    out = flex_attention(qw, kw, vw, score_mod=score_mod, scale=scale)
    return unpartition(out, b, h, w, shift)


def triton_window_attention(q, k, v, table, *, window, shift, scale):
    return ak.window_attention(q, k, v, table, window=window, shift=shift, scale=scale, backend="triton")


def competitor_fns(dynamic: bool) -> dict:
    return {
        "eager": reference.window_attention,
        "compiled": torch.compile(reference.window_attention, dynamic=dynamic),
        "sdpa": sdpa_window_attention,
        "flex": torch.compile(flex_window_attention, dynamic=dynamic),
        "triton": triton_window_attention,
    }


# ---- measurement ---------------------------------------------------------------------------

def make_inputs(shape, dtype, layout, gen):
    b, h, w, heads = shape
    if layout == "packed":
        qkv = torch.randn(b, h, w, 3, heads, HEAD_DIM, device="cuda", dtype=dtype, generator=gen)
        q, k, v = qkv.requires_grad_(True).unbind(3)  # non-leaf views: grads w.r.t. them skip unbind
    else:
        q, k, v = (torch.randn(b, h, w, heads, HEAD_DIM, device="cuda", dtype=dtype, generator=gen).requires_grad_()
                   for _ in range(3))
    table = (0.02 * torch.randn((2 * WINDOW - 1) ** 2, heads, device="cuda", generator=gen)).requires_grad_()
    grad = torch.randn(b, h, w, heads, HEAD_DIM, device="cuda", dtype=dtype, generator=gen)
    return q, k, v, table, grad


def copy_bandwidth_gbs() -> float:
    """Device-to-device copy rate (bytes read + written), the achievable HBM rate."""
    import triton.testing

    src = torch.empty(2**28, dtype=torch.float32, device="cuda")  # 1 GiB
    dst = torch.empty_like(src)
    ms = triton.testing.do_bench(lambda: dst.copy_(src), warmup=20, rep=100, return_mode="median")
    return 2 * src.numel() * 4 / ms / 1e6


def relative_error(actual, expected) -> float:
    """max |actual − expected| / max |expected| over a tuple of tensors."""
    return max(((a.float() - e).abs().max() / e.abs().max()).item() for a, e in zip(actual, expected))


def calls(fns, args, q, k, v, table, grad):
    """{(mode, competitor): a call returning the outputs compared with the reference}."""
    kwargs = dict(window=WINDOW, shift=args.shift, scale=HEAD_DIM**-0.5)
    out = {}
    for mode in args.modes:
        for name in args.competitors:
            fn = fns[name]
            if mode == "fwd":
                def call(fn=fn):
                    with torch.no_grad():
                        return (fn(q, k, v, table, **kwargs),)
            else:
                def call(fn=fn):
                    with torch.autograd.set_multithreading_enabled(not args.autograd_caller_thread):
                        return torch.autograd.grad(fn(q, k, v, table, **kwargs), (q, k, v, table), grad)
            out[mode, name] = call
    return out


def add_speedups(rows: list[dict]) -> None:
    """Ours against the fastest other competitor of the same (dtype, shape, mode): ``speedup``
    by the do_bench medians; ``graph_speedup`` by the graph replays, only where every competitor
    timed by do_bench was also captured (else the fastest might be the one left out)."""
    groups = {}
    for row in rows:
        groups.setdefault((row.get("dtype"), row.get("shape"), row.get("mode")), []).append(row)
    for group in groups.values():
        ours = next((r for r in group if r.get("competitor") == "triton"), None)
        if ours is None:
            continue
        timed = [r for r in group if r.get("competitor") != "triton" and "ms" in r]
        if timed and "ms" in ours:
            ours["speedup"] = min(r["ms"] for r in timed) / ours["ms"]
        if timed and "graph_ms" in ours and all("graph_ms" in r for r in timed):
            ours["graph_speedup"] = min(r["graph_ms"] for r in timed) / ours["graph_ms"]


def measure_group(fns, args, shape_name, dtype_name, gen, hbm, save) -> list[dict]:
    """Every competitor and mode at one (shape, dtype); ``save(rows)`` after each, so that a run
    stopped by its time limit keeps what it measured."""
    torch._dynamo.reset()  # a fresh recompile count for this group's static graphs
    q, k, v, table, grad = make_inputs(SHAPES[shape_name], DTYPES[dtype_name], args.layout, gen)
    kwargs = dict(window=WINDOW, shift=args.shift, scale=HEAD_DIM**-0.5)
    by_key = calls(fns, args, q, k, v, table, grad)
    # Float32 reference outputs for the self-check of every competitor.
    ref_inputs = [t.detach().float().requires_grad_() for t in (q, k, v, table)]
    ref_out = reference.window_attention(*ref_inputs, **kwargs)
    expected = {"fwd": (ref_out.detach(),),
                "fwd+bwd": torch.autograd.grad(ref_out, ref_inputs, grad.float())}
    del ref_inputs, ref_out
    unit = q.numel() * q.element_size()  # bytes of one of q, k, v, out

    rows = []
    for (mode, name), call in by_key.items():
        row = dict(dtype=dtype_name, shape=shape_name, mode=mode, competitor=name)
        try:
            start = time.perf_counter()
            outputs = call()  # compiles, outside the timings
            torch.cuda.synchronize()
            row["first_s"] = time.perf_counter() - start
            row["rel_err"] = relative_error(outputs, expected[mode])
            del outputs
            row.update(common.try_measure(call, warmup_ms=args.warmup_ms, rep_ms=args.rep_ms, graph=True))
        except Exception as err:  # noqa: BLE001 - a failing competitor is a result
            torch.cuda.empty_cache()
            row["error"] = common.error_text(err)
        floor = (4 if mode == "fwd" else 8) * unit
        if "ms" in row:
            row["gbs"] = floor / row["ms"] / 1e6
            row["pct_hbm"] = 100 * row["gbs"] / hbm
        if "graph_ms" in row:
            row["graph_pct_hbm"] = 100 * floor / row["graph_ms"] / 1e6 / hbm
        rows.append(row)
        print(_line(row), flush=True)
        save(rows)
    add_speedups(rows)
    save(rows)
    return rows


def warm_compiled(args) -> None:
    """Build the compiled competitors of every (shape, dtype) in ``args.compile_workers``
    parallel child processes, untimed, within ``args.compile_budget_s`` (errors are left for
    the timed run to record)."""
    compiled = [c for c in args.competitors if c in COMPILED]
    if not compiled or args.compile_workers < 1:
        return
    command = [sys.executable, "-m", "bench.window_attention", "--competitors", ",".join(compiled),
               "--modes", ",".join(args.modes), "--shift", str(args.shift), "--layout", args.layout]
    command += ["--dynamic"] if args.dynamic else []
    jobs = [f"{shape}:{dtype}" for shape in args.shapes for dtype in args.dtypes]
    common.build_in_parallel([command + ["--warm", job] for job in jobs], args.compile_workers, args.compile_budget_s,
                             f"{','.join(compiled)} for each (shape, dtype)")


def warm_group(args) -> int:
    """One --warm child: every compiled competitor and mode at one (shape, dtype), called once;
    exit status 1 if any of them failed."""
    shape_name, dtype_name = args.warm.split(":")
    gen = torch.Generator(device="cuda").manual_seed(0)
    q, k, v, table, grad = make_inputs(SHAPES[shape_name], DTYPES[dtype_name], args.layout, gen)
    failed = 0
    for call in calls(competitor_fns(dynamic=args.dynamic), args, q, k, v, table, grad).values():
        try:
            call()
        except Exception as err:  # noqa: BLE001 - the timed run records it
            print(common.error_text(err), file=sys.stderr)
            failed = 1
    return failed


def run(args) -> list[dict]:
    gen = torch.Generator(device="cuda").manual_seed(0)
    warm_compiled(args)
    fns = competitor_fns(dynamic=args.dynamic)
    hbm = copy_bandwidth_gbs()
    print(f"device-to-device copy: {hbm:.0f} GB/s")
    if "fwd+bwd" in args.modes:
        # The first forward+backward shape of a process has never captured (every competitor,
        # retry included; later shapes do): a throwaway one at the smallest shape goes first.
        first = [c for c in args.competitors if c not in COMPILED][:1] or args.competitors[:1]  # no cold build
        primer = argparse.Namespace(**{**vars(args), "modes": ["fwd+bwd"], "competitors": first})
        print("priming the forward+backward graph capture (not a result):", flush=True)
        measure_group(fns, primer, min(SHAPES, key=lambda name: math.prod(SHAPES[name])), args.dtypes[0], gen, hbm,
                      lambda group: None)
    rows, start = [], time.perf_counter()
    for shape_name in args.shapes:  # the model's largest level first, in both dtypes
        for dtype_name in args.dtypes:
            if time.perf_counter() - start > args.budget_s:
                print(f"skipping {dtype_name} {shape_name}: time budget of {args.budget_s} s spent")
                rows.append(dict(dtype=dtype_name, shape=shape_name, error="skipped (--budget-s)"))
                continue
            done = list(rows)
            rows += measure_group(fns, args, shape_name, dtype_name, gen, hbm, lambda group: common.write_results(
                "window_attention", done + group, COLUMNS, args.out, "partial: run in progress"))
            torch.cuda.empty_cache()
    return rows


def _line(row: dict) -> str:
    head = f"{row['dtype']:5} {row['shape']:5} {row['mode']:8} {row['competitor']:9}"
    if "ms" not in row:
        return f"{head} {row.get('error', '?')}"
    graph = f" graph {row['graph_ms']:.4f} ms" if "graph_ms" in row else f" graph: {row.get('graph_error', '-')[:160]}"
    return (f"{head} {row['ms']:8.4f} ms {row['peak_mb']:8.1f} MB {row['gbs']:7.0f} GB/s "
            f"({row['pct_hbm']:4.1f} % of copy) rel err {row['rel_err']:.1e} first call {row['first_s']:.1f} s{graph}")


COLUMNS = ["dtype", "shape", "mode", "competitor", "ms", "host_ms", "graph_ms", "peak_mb", "gbs", "pct_hbm",
           "graph_pct_hbm", "speedup", "graph_speedup", "rel_err", "first_s", "error"]


def targets(rows: list[dict]) -> list[str]:
    """The issue's targets at level 0, stride 2, bf16."""
    def get(mode, name):
        return next((r for r in rows if r["dtype"] == "bf16" and r["shape"] == "s2l0" and r["mode"] == mode
                     and r["competitor"] == name and "ms" in r), None)

    def verdict(eager, graph, goal):
        """Met by both timings, by the graph replays only, or missed."""
        if eager >= goal:
            return "met"
        return "met in graph replay only (not by the do_bench median)" if graph is not None and graph >= goal else "MISSED"

    lines = []
    both = get("fwd+bwd", "triton")
    if both and "speedup" in both:
        graph = both.get("graph_speedup")
        lines.append(f"fwd+bwd s2l0 bf16: {both['speedup']:.2f}x the fastest competitor by do_bench, "
                     + (f"{graph:.2f}x in graphs" if graph is not None else "graphs not measured")
                     + " (target >= 3): " + verdict(both["speedup"], graph, 3))
    fwd = get("fwd", "triton")
    if fwd:
        graph = fwd.get("graph_pct_hbm")
        lines.append(f"fwd s2l0 bf16: {fwd['pct_hbm']:.1f} % of the copy rate at the bytes floor by do_bench, "
                     + (f"{graph:.1f} % in graphs" if graph is not None else "graphs not measured")
                     + " (target >= 50): " + verdict(fwd["pct_hbm"], graph, 50))
    if both:
        b, h, w, heads = SHAPES["s2l0"]
        qkv_mb = 3 * b * h * w * heads * HEAD_DIM * 2 / 2**20
        lines.append(f"fwd+bwd s2l0 bf16 peak extra {both['peak_mb']:.0f} MB vs 2 x size(q+k+v) = {2 * qkv_mb:.0f} MB: "
                     + ("met" if both["peak_mb"] <= 2 * qkv_mb else "MISSED"))
    return lines


def build_parser() -> argparse.ArgumentParser:
    def csv(choices):
        def parse(text):
            items = text.split(",")
            unknown = [x for x in items if x not in choices]
            if unknown:
                raise argparse.ArgumentTypeError(f"unknown {unknown}; choose from {','.join(choices)}")
            return items
        return parse

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", type=csv(tuple(SHAPES)), default=list(SHAPES), help=",".join(SHAPES))
    parser.add_argument("--dtypes", type=csv(tuple(DTYPES)), default=list(DTYPES), help="bf16,fp16")
    parser.add_argument("--modes", type=csv(MODES), default=list(MODES), help="fwd,fwd+bwd")
    parser.add_argument("--competitors", type=csv(COMPETITORS), default=list(COMPETITORS), help=",".join(COMPETITORS))
    parser.add_argument("--shift", type=int, choices=(0, 3), default=3, help="the model alternates 0 and 3")
    parser.add_argument("--layout", choices=("packed", "separate"), default="packed")
    parser.add_argument("--dynamic", action="store_true",
                        help="torch.compile with dynamic shapes (one graph; Inductor builds it about 5x more slowly)")
    common.add_build_options(parser, "the compiled competitors", budget_s=300)
    parser.add_argument("--autograd-caller-thread", action="store_true",
                        help="run every competitor's backward on the calling thread "
                             "(torch.autograd.set_multithreading_enabled(False)), not the engine's CUDA thread: "
                             "no hand-off between threads in the eager timings")
    parser.add_argument("--warmup-ms", type=int, default=10)
    parser.add_argument("--rep-ms", type=int, default=40)
    parser.add_argument("--budget-s", type=float, default=120,
                        help="start no new (dtype, shape) group after this many seconds")
    parser.add_argument("--out", type=Path, default=common.RESULTS)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        parser.error("needs a CUDA device")
    if args.warm:
        sys.exit(warm_group(args))

    start = time.perf_counter()
    rows = run(args)
    lines = targets(rows)
    backward_thread = "the calling thread" if args.autograd_caller_thread else "the autograd engine's CUDA thread"
    notes = (f"shift {args.shift}, layout {args.layout}, window {WINDOW}, d {HEAD_DIM}; SDPA backend "
             f"EFFICIENT_ATTENTION; backward on {backward_thread}; "
             f"bytes floor 4 (fwd) / 8 (fwd+bwd) tensors of q's size; "
             f"total {time.perf_counter() - start:.0f} s\n\n" + "\n".join(f"- {line}" for line in lines))
    path = common.write_results("window_attention", rows, COLUMNS, args.out, notes)
    print()
    print(common.markdown_table([r for r in rows if r.get("competitor") == "triton" or "error" in r], COLUMNS))
    print("\n".join(lines))
    print(f"results: {path} ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
