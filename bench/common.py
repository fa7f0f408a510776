"""Shared benchmark helpers: environment record, timing with peak memory, result files.

GPU timings are medians of ``triton.testing.do_bench``; peak memory is the allocator's peak
during one call minus what was allocated before it ("extra" memory: outputs and gradients
included, inputs excluded).
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import platform
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Optional

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def environment() -> dict:
    env = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
    }
    try:
        import triton

        env["triton"] = triton.__version__
    except ImportError:
        pass
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        env.update(card=props.name, sms=props.multi_processor_count, memory_gb=round(props.total_memory / 2**30, 1),
                   cuda=torch.version.cuda)
    return env


@contextlib.contextmanager
def patched(module, **values):
    """Module attributes (an op's launch settings) set to ``values`` for the duration of the block."""
    saved = {name: getattr(module, name) for name in values}
    for name, value in values.items():
        setattr(module, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(module, name, value)


def add_build_options(parser, what: str, budget_s: float, max_workers: Optional[int] = None) -> None:
    """A benchmark's options for :func:`build_in_parallel`: ``--compile-workers`` (half the
    CPUs by default, at most ``max_workers``), ``--compile-budget-s`` and the hidden
    ``--warm`` that makes a process one of the children."""
    workers = max(1, len(os.sched_getaffinity(0)) // 2)
    parser.add_argument("--compile-workers", type=int, default=min(workers, max_workers or workers),
                        help=f"child processes that build {what} first (0: none)")
    parser.add_argument("--compile-budget-s", type=float, default=budget_s,
                        help="seconds for that build; children still running then are killed")
    parser.add_argument("--warm", default=None, help=argparse.SUPPRESS)


def build_in_parallel(commands: list[list[str]], workers: int, budget_s: float, what: str) -> list[Optional[int]]:
    """Run each command in a child process, ``workers`` at a time, from the repository's root
    (output discarded), all within ``budget_s`` seconds, and print how long building ``what``
    took: the exit codes, None for a command killed or never started when the budget ran out.
    The benchmarks build their torch.compile competitors this way before timing anything, so
    that Inductor's on-disk caches serve the timed process (measured on the CPU backend only,
    2026-12-23: a static graph's first call 35 s cold, 3 s warm). Each child gets its share of
    the CPUs for Inductor's compile workers and keeps no autotuning results: those chosen while
    the children share the GPU would stand for the timed run."""
    workers = max(1, workers)
    root = Path(__file__).resolve().parent.parent
    env = dict(os.environ, TORCHINDUCTOR_AUTOTUNE_LOCAL_CACHE="0",
               TORCHINDUCTOR_COMPILE_THREADS=str(max(1, len(os.sched_getaffinity(0)) // workers)))
    start = time.monotonic()
    deadline = start + budget_s

    def run(command):
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        try:
            return subprocess.run(command, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  timeout=left).returncode
        except subprocess.TimeoutExpired:
            return None

    with ThreadPoolExecutor(workers) as pool:
        codes = list(pool.map(run, commands))
    print(f"built {what}: {len(commands)} in {workers} processes, {time.monotonic() - start:.0f} s "
          f"({sum(c != 0 for c in codes)} with an error or out of time)", flush=True)
    return codes


def measure_cuda(fn: Callable[[], object], warmup_ms: int = 50, rep_ms: int = 200, host_calls: int = 10,
                 graph: bool = False) -> dict:
    """Median ms (``do_bench``), peak extra MB and host ms of one call of ``fn``.

    ``host_ms`` is the host's time to issue one call (``host_calls`` back to back, no
    synchronisation; 0 skips it): when it comes near ``ms``, the do_bench median measures the
    launch path rather than the GPU (its events bracket the host whenever issuing a call takes
    longer than the L2-flush kernel before it). A call that synchronises inside shows
    ``host_ms`` ≈ ``ms``. ``graph``: also ``graph_ms``, the median of calls replayed from a CUDA
    graph (:func:`graph_replay_ms`: the GPU's time alone, without the host's launch path or an L2
    flush), or ``graph_error`` where ``fn`` cannot be captured.
    """
    import triton.testing

    fn()  # compile / autotune outside the measurement
    torch.cuda.synchronize()
    torch.cuda.empty_cache()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    peak_mb = (torch.cuda.max_memory_allocated() - base) / 2**20
    ms = triton.testing.do_bench(fn, warmup=warmup_ms, rep=rep_ms, return_mode="median")
    result = {"ms": ms, "peak_mb": peak_mb}
    if host_calls:
        start = time.perf_counter()
        for _ in range(host_calls):
            fn()
        result["host_ms"] = (time.perf_counter() - start) * 1e3 / host_calls
        torch.cuda.synchronize()
    if graph:
        # A failed capture is retried once after emptying the allocator's cache (both errors
        # are kept): in the runs of 2026-12-22 the first forward+backward shape of a window
        # benchmark process failed to capture for every competitor, retry included, and every
        # later shape captured.
        errors = []
        for _ in range(2):
            try:
                result["graph_ms"] = graph_replay_ms(fn, rep_ms, ms)
                break
            except Exception as err:  # host synchronisation or CPU tensors inside fn
                torch.cuda.synchronize()
                torch.cuda.empty_cache()
                errors.append(error_text(err))
        if errors:
            result["graph_error"] = " | retry: ".join(errors) if "graph_ms" not in result else f"(retry captured) {errors[0]}"
    return result


def capture_graph(fn: Callable[[], object], calls: int = 1, warmup: int = 1):
    """(graph, the last captured call's output): ``warmup`` eager calls on a side stream (kernels
    compiled, workspaces allocated), then ``calls`` calls captured in ``thread_local`` error
    mode (see :func:`graph_replay_ms`)."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(warmup):
            fn()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, capture_error_mode="thread_local"):
        for _ in range(calls):
            output = fn()
    return graph, output


def graph_replay_ms(fn: Callable[[], object], rep_ms: int, estimate_ms: float, min_graph_ms: float = 5.0) -> float:
    """Median ms of ``fn`` replayed from a CUDA graph that holds enough calls back to back to
    last about ``min_graph_ms`` (one replay's launch cost spread over them): the GPU's time
    alone. Captured in ``thread_local`` error mode, so that the autograd engine's worker
    thread, which runs the backward of a captured forward+backward, may make the CUDA calls
    that a global-mode capture forbids to every other thread."""
    calls = max(1, min(100, round(min_graph_ms / max(estimate_ms, 1e-3))))
    graph, _ = capture_graph(fn, calls=calls)
    graph.replay()
    torch.cuda.synchronize()
    replays = max(3, round(rep_ms / max(calls * estimate_ms, 1e-3)))
    events = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)) for _ in range(replays)]
    for start, end in events:
        start.record()
        graph.replay()
        end.record()
    torch.cuda.synchronize()
    times = sorted(start.elapsed_time(end) / calls for start, end in events)
    del graph
    return times[len(times) // 2]


def error_text(err: Exception) -> str:
    """One line for a result row: the exception's type and the start of its first line."""
    text = str(err)
    return f"{type(err).__name__}: {text.splitlines()[0][:200] if text else ''}"


def try_measure(fn: Callable[[], object], **kwargs) -> dict:
    """:func:`measure_cuda`, recording an error (OOM, unsupported) instead of raising."""
    try:
        return measure_cuda(fn, **kwargs)
    except Exception as err:  # a failing competitor is a result, not a crash of the benchmark
        torch.cuda.empty_cache()
        return {"error": error_text(err)}


def compare_impls(run: Callable[[str], object], impls: tuple, fields: dict, floor_bytes: Optional[float] = None,
                  flops: Optional[float] = None, context: Callable = contextlib.nullcontext) -> list[dict]:
    """One row per implementation of a layer: ``fields``, ``impl``, the timing of ``run(impl)``
    (:func:`try_measure`, CUDA graph, under ``no_grad`` and then ``context()``, which may be
    ``torch.enable_grad``) and the floors' rates (``GB/s`` where ``floor_bytes``, ``TFLOP/s``
    where ``flops``) at graph time. The last row (ours) also gets ``× <first>`` (the first
    implementation's time over its own) and ``max_rel_diff`` (its output against the first's;
    a tuple of tensors, gradients say, counts as one flat vector)."""
    rows, outputs, times = [], {}, {}
    for impl in impls:
        with torch.no_grad(), context():
            out = run(impl)
            outputs[impl] = torch.cat([t.float().flatten() for t in (out if isinstance(out, (tuple, list)) else [out])])
            result = try_measure(lambda impl=impl: run(impl), graph=True)
        row = {**fields, "impl": impl, **result}
        ms = result.get("graph_ms", result.get("ms"))
        if ms:
            times[impl] = ms
            if floor_bytes is not None:
                row["GB/s"] = floor_bytes / ms / 1e6
            if flops is not None:
                row["TFLOP/s"] = flops / ms / 1e9
        rows.append(row)
    base, ours = impls[0], impls[-1]
    if base in times and ours in times:
        rows[-1][f"× {base}"] = times[base] / times[ours]
        ref = outputs[base]
        rows[-1]["max_rel_diff"] = ((outputs[ours] - ref).abs().max() / ref.abs().max()).item()
    print(*rows, sep="\n", flush=True)
    return rows


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def write_results(name: str, rows: list[dict], columns: list[str], out_dir: Optional[Path] = None,
                  notes: str = "") -> Path:
    """``<name>.json`` (environment + rows) and ``<name>.md`` (a table) under ``out_dir``."""
    out = Path(out_dir) if out_dir else RESULTS
    out.mkdir(parents=True, exist_ok=True)
    env = environment()
    (out / f"{name}.json").write_text(json.dumps({"environment": env, "rows": rows}, indent=1))
    header = f"# {name}\n\n{', '.join(f'{k} {v}' for k, v in env.items())}\n\n{notes}\n\n"
    (out / f"{name}.md").write_text(header + markdown_table(rows, columns) + "\n")
    return out / f"{name}.json"


class ResultFile:
    """The rows of one result file, rewritten after every row: a run cut off keeps what it measured."""

    def __init__(self, name: str, columns: list[str], out_dir: Optional[Path] = None, notes: str = ""):
        self.name, self.columns, self.out_dir, self.notes = name, columns, out_dir, notes
        self.rows: list[dict] = []

    def add(self, row: dict) -> None:
        self.rows.append(row)
        print(json.dumps(row), flush=True)
        write_results(self.name, self.rows, self.columns, self.out_dir, self.notes)
