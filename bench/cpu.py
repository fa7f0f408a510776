"""CPU benchmark of the cpp backend against the torch reference (pytest-benchmark).

Every kernel call of one model forward on a 480×270 pair at stride 2 (the images are padded to
multiples of 8·s = 16, i.e. 480×272, so level ℓ is 136/2^ℓ × 240/2^ℓ; the shapes are recorded by
wrapping ``aau_kernels.dispatch.resolve`` during that forward), forward and forward + backward,
reference vs cpp. Then the whole model forward (``build_model("base")``, eval, no_grad) on a
480×272 pair with each backend, each in its own subprocess for a clean peak RSS. torch uses as
many threads as the process may use cores. Results: ``<out>/cpu.json`` and ``cpu.md``.

    python bench/cpu.py [--out DIR]     # pytest on this file, then the results table
    python -m pytest bench/cpu.py       # the same; output directory from $AAU_BENCH_OUT
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import aau_kernels as ak  # noqa: E402
import aauformer  # noqa: E402
from aau_kernels import dispatch  # noqa: E402
from bench.common import markdown_table, write_results  # noqa: E402

OUT_ENV = "AAU_BENCH_OUT"
CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
OP_PAIR, MODEL_PAIR, STRIDE = (270, 480), (272, 480), 2  # (H, W)
TARGETS = {"forward": 1.5, "forward+backward": 1.2, "model forward": 1.5}
ROUND_BUDGET_S = 1.0  # time per measurement, within 3..30 rounds
COLUMNS = ["op", "level", "shape", "calls", "pass", "torch_ms", "cpp_ms", "speedup", "target",
           "torch_rss_mb", "cpp_rss_mb"]
HAS_CPP = "cpp" in ak.available_backends()
torch.set_num_threads(CORES)


@dataclass(frozen=True)
class TensorSpec:
    shape: tuple
    stride: tuple
    dtype: torch.dtype
    lower_mask: bool  # −inf above the diagonal of the last two dims (the scores of mask="lower")

    def make(self, generator: torch.Generator) -> torch.Tensor:
        t = torch.empty_strided(self.shape, self.stride, dtype=self.dtype).normal_(generator=generator)
        if self.lower_mask:
            t.masked_fill_(torch.ones(self.shape[-2:], dtype=torch.bool).triu(1), float("-inf"))
        return t


@dataclass(frozen=True)
class OpCase:
    op: str
    level: str
    tensors: tuple  # TensorSpec per tensor argument, in call order
    kwargs: tuple  # sorted (name, value) pairs
    calls: int  # how many times one model forward makes this call

    @property
    def id(self) -> str:
        shift = dict(self.kwargs).get("shift")
        return f"{self.op}-{self.level}" + (f"-shift{shift}" if shift else "")


def _spec(t: torch.Tensor) -> TensorSpec:
    lower = t.dim() == 3 and bool(torch.isinf(t).any())
    return TensorSpec(tuple(t.shape), tuple(t.stride()), t.dtype, lower)


def record_model_calls(height: int, width: int, stride: int) -> list[OpCase]:
    """The distinct kernel calls (op, shapes, options) of one base-model forward on an H×W pair."""
    seen: dict = {}
    resolve = dispatch.resolve

    def recording(op, backend, device, args, kwargs):
        tensors = tuple(_spec(a) for a in args)
        key = (op, tuple(t.shape for t in tensors), tuple(sorted(kwargs.items())))
        seen.setdefault(key, [tensors, 0])[1] += 1
        return resolve(op, backend, device, args, kwargs)

    torch.manual_seed(0)
    model = aauformer.build_model("base").eval()
    left, right = torch.randn(2, 1, 3, height, width).unbind(0)
    with mock.patch.object(dispatch, "resolve", recording), torch.no_grad():
        model(left, right, stride=stride)
    widest = max(shapes[0][2] for (op, shapes, _), _v in seen.items() if op == "window_attention")
    cases = []
    for (op, shapes, kwargs), (tensors, calls) in seen.items():
        width_here = shapes[0][2]  # W of [B, H, W, heads, d] and of [R, heads, W, d]
        level = "head" if op == "sinkhorn" else f"L{(widest // width_here).bit_length() - 1}"
        cases.append(OpCase(op, level, tensors, kwargs, calls))
    return sorted(cases, key=lambda c: (c.op, c.level, c.kwargs))


OPS = {"window_attention": ak.window_attention, "row_attention": ak.row_attention, "row_logits": ak.row_logits,
       "sinkhorn": ak.sinkhorn}
CASES = record_model_calls(*OP_PAIR, STRIDE)


def make_call(case: OpCase, pass_: str, backend: str):
    """A closure running one call of `case` (and its backward) on fresh random inputs."""
    generator = torch.Generator().manual_seed(0)
    inputs = [t.make(generator) for t in case.tensors]
    kwargs = dict(case.kwargs, backend=backend)
    op = OPS[case.op]
    if pass_ == "forward":
        def forward():
            with torch.no_grad():
                op(*inputs, **kwargs)
        return forward
    inputs = [t.requires_grad_(True) for t in inputs]
    with torch.no_grad():
        grad_out = torch.randn(op(*inputs, **kwargs).shape, generator=generator)

    def forward_backward():
        torch.autograd.grad(op(*inputs, **kwargs), inputs, grad_out)
    return forward_backward


def timed_rounds(fn) -> int:
    """Rounds for about ROUND_BUDGET_S of measurement (3..30), from one timed call after a warm-up."""
    fn()
    start = time.perf_counter()
    fn()
    return max(3, min(30, round(ROUND_BUDGET_S / (time.perf_counter() - start))))


MODEL_SCRIPT = textwrap.dedent(
    """
    import json, resource, statistics, sys, time
    import torch, aauformer
    backend, threads, height, width, stride, runs = sys.argv[1], *map(int, sys.argv[2:])
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = aauformer.build_model("base", backend=backend).eval()
    left, right = torch.randn(2, 1, 3, height, width).unbind(0)
    def peak_mb():
        # VmHWM belongs to this address space; ru_maxrss would include the parent's at fork
        try:
            with open("/proc/self/status") as status:
                return next(int(line.split()[1]) for line in status if line.startswith("VmHWM")) / 1024
        except OSError:
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    before = peak_mb()
    times = []
    with torch.no_grad():
        for _ in range(runs + 1):  # the first run warms up
            start = time.perf_counter()
            model(left, right, stride=stride)
            times.append(time.perf_counter() - start)
    print(json.dumps({"ms": 1e3 * statistics.median(times[1:]), "peak_rss_mb": peak_mb(), "built_rss_mb": before}))
    """
)


def run_model(backend: str, runs: int = 3) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    args = [sys.executable, "-c", MODEL_SCRIPT, backend, str(CORES), *map(str, MODEL_PAIR), str(STRIDE), str(runs)]
    done = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    if done.returncode != 0:
        return {"error": done.stderr.strip().splitlines()[-1][:200] if done.stderr.strip() else "failed"}
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def results():
    """Collects {row key: row} from the tests; writes cpu.json / cpu.md and prints the table."""
    rows: dict = {}
    yield rows
    ordered = list(rows.values())
    for row in ordered:
        if all(isinstance(row.get(f"{b}_ms"), float) for b in ("torch", "cpp")):  # not an error message
            row["speedup"] = row["torch_ms"] / row["cpp_ms"]
    notes = (
        f"torch threads: {CORES}. Ops: every distinct kernel call of one base-model forward on a "
        f"{OP_PAIR[1]}×{OP_PAIR[0]} pair at stride {STRIDE} (median ms, pytest-benchmark); model: "
        f"{MODEL_PAIR[1]}×{MODEL_PAIR[0]} pair, stride {STRIDE}, eval + no_grad, median of 3 after a warm-up, "
        "peak RSS (VmHWM) of its own process, import and model build included (the JSON rows also hold the "
        "RSS right after the build). "
        "Targets: speedup >= target."
    )
    write_results("cpu", ordered, COLUMNS, os.environ.get(OUT_ENV) or None, notes=notes)
    print("\n" + markdown_table(ordered, COLUMNS))


@pytest.mark.parametrize("backend", ["torch", "cpp"])
@pytest.mark.parametrize("pass_", ["forward", "forward+backward"])
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_op(benchmark, results, case, pass_, backend):
    shift = dict(case.kwargs).get("shift")
    row = results.setdefault((case.id, pass_), {
        "op": case.op + (f" shift {shift}" if shift else ""), "level": case.level,
        "shape": "×".join(map(str, case.tensors[0].shape)), "calls": case.calls, "pass": pass_,
        "target": TARGETS[pass_],
    })
    if backend == "cpp" and not HAS_CPP:
        pytest.skip("the C++ extension is not built")
    fn = make_call(case, pass_, backend)
    benchmark.group = f"{case.id} {pass_}"
    benchmark.pedantic(fn, rounds=timed_rounds(fn), iterations=1)
    row[f"{backend}_ms"] = benchmark.stats.stats.median * 1e3


def test_model_forward(results):
    row = results.setdefault("model", {
        "op": "model forward (base)", "level": "all", "shape": f"1×3×{MODEL_PAIR[0]}×{MODEL_PAIR[1]}", "calls": 1,
        "pass": "forward", "target": TARGETS["model forward"],
    })
    for backend in ("torch", "cpp") if HAS_CPP else ("torch",):
        measured = run_model(backend)
        if "error" in measured:
            row[f"{backend}_ms"] = measured["error"]
            continue
        row[f"{backend}_ms"], row[f"{backend}_rss_mb"] = measured["ms"], measured["peak_rss_mb"]
        row[f"{backend}_built_rss_mb"] = measured["built_rss_mb"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="results directory (default bench/results)")
    args, extra = parser.parse_known_args()
    if args.out:
        os.environ[OUT_ENV] = str(Path(args.out).resolve())
    code = pytest.main([__file__, "-q", "-p", "no:cacheprovider", "--benchmark-sort=name",
                        "--benchmark-columns=median,min,max,rounds", *extra])
    out = Path(os.environ.get(OUT_ENV) or ROOT / "bench" / "results")
    if (out / "cpu.md").exists():
        print((out / "cpu.md").read_text())
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
