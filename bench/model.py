"""Whole-model benchmark on one GPU (the paper's Table 7 setting: 960×540, batch 1).

Inference latency (median of do_bench) and peak extra memory per stride, backend, compile
mode and precision; parameters and FLOPs (torch.utils.flop_counter on the reference path);
one training step (forward, loss, backward, AdamW) at stride 3 on a 384×768 crop (also with
cudnn.benchmark, captured in a CUDA graph, and under torch.compile) and the largest crop that
fits a 24 GB budget at strides 2 and 1; profiles of the fused model (share of GPU time per
kernel, per op and per kernel category) at stride 2 and of its training step at stride 3, and
with ``--profile-compiled`` of both backends' compiled bf16 inference at stride 2 (what
Inductor leaves to each: the shared layers' time against the attention's); the fused model captured
in a CUDA graph and replayed (what an application that reuses one input size can do: it
removes the host's launch path). bf16 inference runs the model as ``aauformer infer`` does,
with its convolution and linear weights cast once (``autocast_weights``: the same outputs).

Before any timing, ``--compile-workers`` child processes build every torch.compile variant
(inference per backend, stride and precision; the stride-3 training step per backend) in
parallel, untimed, within ``--compile-budget-s``, so that the timed process finds them in
Inductor's on-disk caches (its compiled rows' first calls then load rather than build).

    python bench/model.py --out DIR                    # everything
    python bench/model.py --strides 2 3 --no-train     # a subset
    python bench/model.py --strides 2 --compile-strides 2 --precisions bf16 --no-train \
        --no-resolutions --profile-compiled             # stride 2 and its compiled profiles
"""
from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import aauformer  # noqa: E402
from aauformer.inference import autocast_weights  # noqa: E402
from bench.common import ResultFile, add_build_options, build_in_parallel, environment, error_text, try_measure, write_results  # noqa: E402

HEIGHT, WIDTH = 540, 960
BUDGET_GB = 24
PAPER_TABLE7 = {2: (0.54, 12.9), 3: (0.21, 5.3), 4: (0.13, 3.3)}  # RTX 3090: seconds, GB


def inputs(h, w, seed=0):
    gen = torch.Generator(device="cuda").manual_seed(seed)
    return [torch.randn(1, 3, h, w, generator=gen, device="cuda") for _ in range(2)]


def build(backend):
    torch.manual_seed(0)
    return aauformer.build_model("base", backend=backend).cuda()


def for_inference(model, precision):
    """The model as ``aauformer infer`` runs it: in bf16, :func:`aauformer.inference.autocast_weights`'s
    copy (weights cast once, the same outputs under autocast)."""
    return autocast_weights(model, torch.bfloat16) if precision == "bf16" else model.eval()


def count_flops(model, left, right, stride):
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(left, right, stride)
    return counter.get_total_flops()


def graphed(model, left, right, stride, precision):
    """The model's forward replayed by :class:`aauformer.CudaGraphForward` (disparity only), and
    the peak MB of its first call (eager warm-ups, then the capture, whose pool the graph keeps;
    replays allocate only the returned copy)."""
    runner = aauformer.CudaGraphForward(model, max_graphs=1, outputs=("disp",))

    def replay():
        with torch.autocast("cuda", torch.bfloat16, enabled=precision == "bf16"):
            return runner(left, right, stride)["disp"]

    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    replay()
    torch.cuda.synchronize()
    return replay, (torch.cuda.max_memory_allocated() - base) / 2**20


def compile_jobs(args) -> list[dict]:
    """The torch.compile variants the timed run will build: inference per (backend, stride,
    precision) at the compile strides (and bf16 at stride 2 per backend for
    ``--profile-compiled``), and the stride-3 training step per backend."""
    if not args.compile:
        return []
    jobs = []
    if args.inference:
        jobs += [dict(kind="inference", backend=b, stride=s, precision=p)
                 for b in args.backends for s in args.strides if s in args.compile_strides for p in args.precisions]
    if args.profile_compiled:
        jobs += [job for job in (dict(kind="inference", backend=b, stride=2, precision="bf16") for b in args.backends)
                 if job not in jobs]
    if args.train and 3 in args.train_strides:
        jobs += [dict(kind="train", backend=b) for b in args.backends]
    return jobs


def warm_job(job: dict) -> None:
    """One --warm child: build one compiled variant by calling it once, untimed."""
    if job["kind"] == "train":
        training_step_fn(torch.compile(build(job["backend"]).train()), 3, 384, 768, "bf16")()
    else:
        runner = torch.compile(for_inference(build(job["backend"]).eval(), job["precision"]))
        left, right = inputs(HEIGHT, WIDTH)
        with torch.no_grad(), torch.autocast("cuda", torch.bfloat16, enabled=job["precision"] == "bf16"):
            runner(left, right, job["stride"])
    torch.cuda.synchronize()


def warm_compiled(args) -> None:
    jobs = compile_jobs(args)
    if not jobs or args.compile_workers < 1:
        return
    build_in_parallel([[sys.executable, "bench/model.py", "--warm", json.dumps(job)] for job in jobs],
                      args.compile_workers, args.compile_budget_s, "the compiled variants")


def measure_inference(args, left, right, results: ResultFile):
    """Per backend: eager, compiled, in a CUDA graph, and compiled in a CUDA graph (the compiled
    forward captured by the same runner: Inductor's fused kernels without the host's launches)."""
    modes = ["eager"] + ["compile"] * args.compile + ["graph"] * args.graph + ["compile_graph"] * (args.compile and args.graph)
    for backend in args.backends:
        model = build(backend).eval()
        nets = {precision: for_inference(model, precision) for precision in args.precisions}
        for mode in modes:
            compiled = mode in ("compile", "compile_graph")
            for stride in args.strides:
                if compiled and stride not in args.compile_strides:
                    continue
                for precision in args.precisions:
                    runner = torch.compile(nets[precision]) if compiled else nets[precision]
                    if compiled:
                        torch._dynamo.reset()  # a fresh graph per shape and dtype (recompile limit)

                    def fn():
                        with torch.no_grad(), torch.autocast("cuda", torch.bfloat16, enabled=precision == "bf16"):
                            return runner(left, right, stride)["disp"]

                    start = time.perf_counter()
                    if mode in ("graph", "compile_graph"):
                        try:
                            replay, pool_mb = graphed(runner, left, right, stride, precision)
                            result = try_measure(replay)
                            result["peak_mb"] = pool_mb
                            del replay  # frees the graph and its pool before the next capture
                        except Exception as err:  # capture failures are results too
                            result = {"error": error_text(err)}
                    else:
                        result = try_measure(fn)
                    results.add(dict(stride=stride, backend=backend, compiled=compiled,
                                     graphed=mode in ("graph", "compile_graph"), precision=precision,
                                     **result, wall_s=round(time.perf_counter() - start, 1)))
                    gc.collect()
                    torch.cuda.empty_cache()
        del model, nets


RESOLUTIONS = [(270, 480), (540, 960), (1080, 1920)]


def measure_resolutions(args, results: ResultFile):
    """bf16 inference latency and memory vs input size at strides 2 and 3 (eager)."""
    for backend in args.backends:
        model = for_inference(build(backend), "bf16")
        for h, w in RESOLUTIONS:
            left, right = inputs(h, w, seed=2)
            for stride in (2, 3):

                def fn():
                    with torch.no_grad(), torch.autocast("cuda", torch.bfloat16):
                        return model(left, right, stride)["disp"]

                results.add(dict(resolution=f"{w}x{h}", stride=stride, backend=backend, **try_measure(fn, rep_ms=100)))
                gc.collect()
                torch.cuda.empty_cache()
        del model


def training_step_fn(model, stride, h, w, precision, graphed=False, on_phase=lambda phase: None):
    """One training step: forward, loss, backward, AdamW. ``graphed``: what ``aauformer train
    --cuda_graph`` does — forward, loss and backward replayed from a CUDA graph captured at the
    third call (the first two warm up), the optimizer step eager. ``on_phase`` is told when the
    backward and the optimizer step begin (bench/memory_peak.py)."""
    left, right = inputs(h, w, seed=1)
    batch = {"left": left, "right": right, "disp": torch.rand(1, h, w, device="cuda") * 60 + 1}
    criterion = aauformer.AAUformerLoss()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)

    def gradients(batch):
        with torch.autocast("cuda", torch.bfloat16, enabled=precision == "bf16", cache_enabled=not graphed):
            out = model(batch["left"], batch["right"], stride)
        loss = criterion(out, batch["disp"])["total"]
        on_phase("backward")
        loss.backward()
        return loss

    runner = aauformer.CudaGraphTrainStep(gradients, model.parameters()) if graphed else gradients

    def step():
        loss = runner(batch)
        on_phase("optimizer")
        opt.step()
        # No gradients are held between steps, so the peak above what was allocated before a
        # step counts the step's own (the graphed step puts its graph's back before a replay).
        opt.zero_grad(set_to_none=True)
        return loss

    return step


def graphed_training_step(model, stride, h, w, precision):
    """The graphed training step and the peak MB of its second warm-up and its capture (the
    graph keeps that pool; a replay allocates only the eager AdamW step's temporaries). The
    baseline follows the first warm-up, which made AdamW's state, as the eager rows' does."""
    step = training_step_fn(model, stride, h, w, precision, graphed=True)
    step()
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    for _ in range(2):
        step()
    torch.cuda.synchronize()
    return step, (torch.cuda.max_memory_allocated() - base) / 2**20


def measure_training(args, results: ResultFile):
    """One step per stride and backend with cuDNN's default algorithm choice; at stride 3 also with
    ``cudnn.benchmark`` (the crop is fixed, so cuDNN may time its algorithms once: its default
    picks FFT tiling for the head's float32 weight gradients, thousands of small launches).
    ``peak_mb``: above the weights and AdamW's state, the step's gradients included
    (``gradients_in_peak``; rows before 2026-12-22's fifth run held the previous step's
    gradients in the baseline, so their peaks leave the gradients out)."""
    crops = {3: [(384, 768)], 2: [(384, 768), (320, 640), (256, 512)], 1: [(256, 512), (192, 384), (128, 256)]}
    for backend in args.backends:
        model = build(backend).train()
        for stride, sizes in crops.items():
            if stride not in args.train_strides:
                continue
            for h, w in sizes:
                result = try_measure(training_step_fn(model, stride, h, w, "bf16"), warmup_ms=25, rep_ms=100)
                row = dict(stride=stride, crop=f"{h}x{w}", backend=backend, precision="bf16", cudnn_benchmark=False,
                           gradients_in_peak=True, **result)
                row["fits_24gb"] = "error" not in result and result["peak_mb"] / 1024 < BUDGET_GB
                results.add(row)
                if stride != 3 and row["fits_24gb"]:
                    break  # the largest crop of the list that fits the budget
                gc.collect()
                torch.cuda.empty_cache()
        if 3 in args.train_strides:
            previous, torch.backends.cudnn.benchmark = torch.backends.cudnn.benchmark, True
            try:
                result = try_measure(training_step_fn(model, 3, 384, 768, "bf16"), warmup_ms=25, rep_ms=100)
            finally:
                torch.backends.cudnn.benchmark = previous
            results.add(dict(stride=3, crop="384x768", backend=backend, precision="bf16", cudnn_benchmark=True,
                             gradients_in_peak=True, **result))
            try:
                graphed_step, pool_mb = graphed_training_step(model, 3, 384, 768, "bf16")
                result = {**try_measure(graphed_step, warmup_ms=25, rep_ms=100), "peak_mb": pool_mb}
                del graphed_step
            except Exception as err:  # a capture failure is a result too
                result = {"error": error_text(err)}
            results.add(dict(stride=3, crop="384x768", backend=backend, precision="bf16", graphed=True,
                             gradients_in_peak=True, **result))
            if args.compile:  # Inductor's fused forward and backward, with their host launches cut to a few
                torch._dynamo.reset()
                result = try_measure(training_step_fn(torch.compile(model), 3, 384, 768, "bf16"), warmup_ms=25, rep_ms=100)
                results.add(dict(stride=3, crop="384x768", backend=backend, precision="bf16", compiled=True,
                                 gradients_in_peak=True, **result))
        del model
        gc.collect()
        torch.cuda.empty_cache()


# Our Triton kernels by name, then the categories of library kernels by name pattern (first
# match wins).
OUR_KERNELS = {
    "window attention": ("_window_attention_fwd_kernel", "_window_attention_bwd_kernel", "_table_grad_kernel"),
    "row attention": ("_attention_fwd_kernel", "_logits_fwd_kernel", "_bwd_delta_kernel", "_bwd_kernel",
                      "_bwd_finish_kernel", "_band_table_grad_kernel"),
    "sinkhorn": ("_sinkhorn_fwd_first_kernel", "_sinkhorn_fwd_pass_kernel", "_sinkhorn_bwd_replay_kernel",
                 "_sinkhorn_bwd_scores_kernel"),
    "layer norm": ("_layer_norm_fwd_kernel", "_layer_norm_bwd_kernel"),
    "conv3x3": ("_conv3x3_fwd_kernel",),
    "linear": ("_linear_fwd_kernel",),
    "mlp": ("_mlp_fwd_kernel",),
}
LIBRARY_PATTERNS = (
    ("convolution", ("fprop", "dgrad", "wgrad", "conv", "implicit_gemm")),
    ("matmul", ("nvjet", "gemm", "cutlass")),
    ("Inductor's fused kernels", ("triton_",)),
)


def kernel_category(name: str) -> str:
    """The category of a CUDA kernel by its name (``other``: PyTorch's elementwise, copies,
    reductions and the rest)."""
    for category, names in OUR_KERNELS.items():
        if name in names:
            return category
    for category, patterns in LIBRARY_PATTERNS:
        if any(p in name for p in patterns):
            return category
    return "other"


def is_kernel(event) -> bool:
    """A profiler event that is GPU work: not a user annotation such as Inductor's "## Call
    CompiledFxGraph ... ##" range, whose device time spans the kernels it encloses."""
    return (event.device_type.name == "CUDA" and event.self_device_time_total > 0
            and not event.is_user_annotation)


def profile_rows(work, warmup=3):
    """Share of CUDA time of one call of ``work``: per kernel, per launching op and input shapes
    (which layer a kernel such as a strided copy belongs to), and per kernel category."""
    from torch.profiler import ProfilerActivity, profile

    for _ in range(warmup):
        work()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA], record_shapes=True) as prof:
        work()
        torch.cuda.synchronize()
    kernels = [e for e in prof.key_averages() if is_kernel(e)]
    total = sum(e.self_device_time_total for e in kernels)

    def share(rows, key):
        top = sorted(rows, key=lambda r: -r["ms"])[:30]
        return [{key: "(all kernels)", "calls": sum(e.count for e in kernels), "ms": total / 1000, "share_%": 100.0}] + top

    by_kernel = [{"kernel": e.key.removeprefix("void ").removeprefix("at::native::")[:150], "calls": e.count,
                  "ms": e.self_device_time_total / 1000, "share_%": 100 * e.self_device_time_total / total} for e in kernels]
    ops = [e for e in prof.key_averages(group_by_input_shape=True)
           if e.device_type.name == "CPU" and e.self_device_time_total > 0]
    by_op = [{"op": f"{e.key} {str(e.input_shapes)[:110]}", "calls": e.count, "ms": e.self_device_time_total / 1000,
              "share_%": 100 * e.self_device_time_total / total} for e in ops]
    by_category = {}
    for e in kernels:
        row = by_category.setdefault(kernel_category(e.key), {"calls": 0, "ms": 0.0})
        row["calls"] += e.count
        row["ms"] += e.self_device_time_total / 1000
    categories = [{"category": c, **r, "share_%": 100 * r["ms"] * 1000 / total} for c, r in by_category.items()]
    return share(by_kernel, "kernel"), share(by_op, "op"), share(categories, "category")


def write_profile(name: str, work, out) -> None:
    """``model_profile_<name>``, ``model_profile_ops_<name>`` and ``model_profile_categories_<name>``."""
    for prefix, key, rows in zip(("", "ops_", "categories_"), ("kernel", "op", "category"), profile_rows(work)):
        write_results(f"model_profile_{prefix}{name}", rows, [key, "calls", "ms", "share_%"], out)


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=None)
    parser.add_argument("--strides", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--backends", nargs="+", default=["torch", "triton"])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--compile-strides", type=int, nargs="+", default=[2, 3])
    parser.add_argument("--no-compile", dest="compile", action="store_false")
    parser.add_argument("--no-graph", dest="graph", action="store_false",
                        help="skip the CUDA-graph rows (inference captured once, replayed)")
    parser.add_argument("--no-inference", dest="inference", action="store_false")
    parser.add_argument("--no-train", dest="train", action="store_false")
    parser.add_argument("--train-strides", type=int, nargs="+", default=[3, 2, 1],
                        help="strides of the training rows (3: the 384×768 crop, its cudnn.benchmark and CUDA-graph rows)")
    parser.add_argument("--no-profile", dest="profile", action="store_false")
    parser.add_argument("--profile-compiled", action="store_true",
                        help="also profile each backend's compiled bf16 inference at stride 2")
    parser.add_argument("--no-resolutions", dest="resolutions", action="store_false")
    add_build_options(parser, "the compiled variants (each holds a model on the GPU)", budget_s=400, max_workers=4)
    args = parser.parse_args(argv)
    torch.backends.cuda.matmul.allow_tf32 = False
    if args.warm:
        warm_job(json.loads(args.warm))
        return

    out = Path(args.out) if args.out else Path(__file__).resolve().parent / "results"
    out.mkdir(parents=True, exist_ok=True)
    warm_compiled(args)
    left, right = inputs(HEIGHT, WIDTH)
    info = {"parameters": sum(p.numel() for p in build("torch").parameters())}
    info["gflops"] = {s: count_flops(build("torch").eval(), left, right, s) / 1e9 for s in args.strides}
    print(json.dumps(info), flush=True)
    (out / "model_info.json").write_text(json.dumps({"environment": environment(), **info}, indent=1))

    notes = f"parameters {info['parameters']}; GFLOPs per stride {info['gflops']}; paper Table 7 (RTX 3090) {PAPER_TABLE7}"
    if args.inference:
        measure_inference(args, left, right, ResultFile(
            "model_inference", ["stride", "backend", "compiled", "graphed", "precision", "ms", "host_ms", "peak_mb", "error"], out, notes))
    if args.profile:  # the fused model: bf16 inference at stride 2, one bf16 training step at stride 3
        model = build("triton")
        train_step = training_step_fn(model, 3, 384, 768, "bf16")
        net = for_inference(model, "bf16")

        def inference():
            with torch.no_grad(), torch.autocast("cuda", torch.bfloat16):
                net(left, right, 2)

        def training():
            model.train()
            train_step()

        for name, work in (("s2", inference), ("train_s3", training)):
            write_profile(name, work, out)
        del model, net, train_step
    if args.profile_compiled:  # what Inductor leaves of each backend's bf16 inference at stride 2
        for backend in args.backends:
            torch._dynamo.reset()
            compiled = torch.compile(for_inference(build(backend), "bf16"))

            def compiled_inference():
                with torch.no_grad(), torch.autocast("cuda", torch.bfloat16):
                    compiled(left, right, 2)

            write_profile(f"compiled_{backend}_s2", compiled_inference, out)
            del compiled
            gc.collect()
            torch.cuda.empty_cache()
    if args.resolutions:
        measure_resolutions(args, ResultFile("model_resolution", ["resolution", "stride", "backend", "ms", "host_ms", "peak_mb", "error"], out))
    if args.train:
        measure_training(args, ResultFile(
            "model_training", ["stride", "crop", "backend", "precision", "cudnn_benchmark", "graphed", "compiled", "ms", "host_ms", "peak_mb",
                               "fits_24gb", "error"], out))


if __name__ == "__main__":
    main()
