"""Compile every Triton kernel launch of the ops for an H100 (sm_90a), without a GPU.

    python -m bench.sm90 [--cases model|all] [--out DIR]   # -> sm90_<cases>_triton<version>.json/.md

Each case calls an op's host code on CPU tensors; every kernel launch it makes is compiled
(Triton -> PTX -> cubin with Triton's own ptxas) instead of run, so no output is computed.
For each launch it records the shared memory, the registers and spill bytes per thread that
`ptxas -v` reports, the kernel's SASS instructions and CTA barriers (static, whole kernel), and
the grid, and marks a launch that fails to compile, needs more shared memory than an H100
block may have (227 KB), or exceeds a grid limit. `model` is the
model's configurations (bf16 and fp32, head dim 16) at 960×540; `all` adds fp16 and head
dims 32 and 64. Exit status 1 when any launch fails those checks.

The compile hook uses Triton internals (JITFunction's argument binding, as `run` does):
checked with Triton 3.6 and 3.9. Host heuristics that ask for the SM count get an H100 SXM's
132 SMs.
"""
from __future__ import annotations

import os
import sys

if "aau_kernels" in sys.modules and os.environ.get("TRITON_INTERPRET", "0") != "0":
    raise RuntimeError("bench.sm90 must be imported before aau_kernels: Triton fixes interpreter mode on import")
os.environ["TRITON_INTERPRET"] = "0"

import argparse  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
from types import SimpleNamespace  # noqa: E402
from typing import Callable  # noqa: E402

import torch  # noqa: E402
import triton  # noqa: E402
from triton.backends.compiler import GPUTarget  # noqa: E402
from triton.backends.nvidia.compiler import get_ptxas  # noqa: E402
from triton.compiler import ASTSource, make_backend  # noqa: E402
from triton.runtime import jit  # noqa: E402

from aau_kernels.conv3x3 import triton as conv3x3  # noqa: E402
from aau_kernels.linear import triton as linear  # noqa: E402
from aau_kernels.layer_norm import triton as layer_norm  # noqa: E402
from aau_kernels.mlp import triton as mlp  # noqa: E402
from aau_kernels.row_attention import triton as row  # noqa: E402
from aau_kernels.sinkhorn import triton as sinkhorn  # noqa: E402
from aau_kernels.window_attention import triton as window  # noqa: E402
from bench import common  # noqa: E402
from bench.conv3x3 import HEIGHT as CONV_HEIGHT, LAYERS as CONV_LAYERS, WIDTH as CONV_WIDTH  # noqa: E402
from bench.linear import LAYERS as LINEAR_LAYERS, LEVEL0_TOKENS  # noqa: E402
from bench.mlp import specs as mlp_specs  # noqa: E402
from bench.row_attention import shape as row_shape  # noqa: E402
from bench.sinkhorn import SHAPES as SINKHORN_SHAPES  # noqa: E402
from bench.window_attention import SHAPES as WINDOW_SHAPES, WINDOW  # noqa: E402

TARGET = GPUTarget("cuda", 90, 32)
H100_SMS = 132
MAX_SHARED = 227 * 1024  # bytes of shared memory one block may use on sm_90
MAX_GRID = (2**31 - 1, 65535, 65535)
COLUMNS = ["case", "kernel", "status", "shared_kb", "regs", "spill_bytes", "warps", "sass", "barriers", "grid"]


def ptxas_report(ptx: str) -> tuple[int, int]:
    """(registers, spill store bytes) per thread from ``ptxas -v`` on the kernel's PTX."""
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "kernel.ptx")
        with open(src, "w") as f:
            f.write(ptx)
        done = subprocess.run([get_ptxas(TARGET.arch).path, "-v", "--gpu-name=sm_90a", src, "-o", src + ".o"],
                              capture_output=True, text=True, check=True)
    log = done.stdout + done.stderr
    return int(re.findall(r"Used (\d+) registers", log)[-1]), int(re.findall(r"(\d+) bytes spill stores", log)[-1])


def sass_counts(cubin: bytes) -> tuple[int, int]:
    """(SASS instructions, CTA barrier instructions) of the whole kernel, counted statically in
    the listing of the nvdisasm beside Triton's ptxas."""
    nvdisasm = os.path.join(os.path.dirname(get_ptxas(TARGET.arch).path), "nvdisasm")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "kernel.cubin")
        with open(path, "wb") as f:
            f.write(cubin)
        listing = subprocess.run([nvdisasm, "-c", path], capture_output=True, text=True, check=True).stdout
    instructions = [line for line in listing.splitlines() if re.search(r"/\*[0-9a-f]{4,}\*/", line)]
    return len(instructions), sum(" BAR." in line for line in instructions)


class Recorder:
    """Replaces JITFunction.run: compile for TARGET, record, launch nothing."""

    def __init__(self):
        self.case = ""
        self.rows: list[dict] = []

    def __call__(self, fn, *args, grid, warmup, **kwargs):
        row = {"case": self.case, "kernel": fn.__name__}
        try:
            backend = make_backend(TARGET)
            binder = jit.create_function_from_signature(fn.signature, fn.params, backend)
            bound, specialization, options = binder(*args, **kwargs)
            options, signature, constexprs, attrs = fn._pack_args(backend, kwargs, bound, specialization, options)
            kernel = triton.compile(ASTSource(fn, signature, constexprs, attrs), target=TARGET,
                                    options=options.__dict__)
            regs, spills = ptxas_report(kernel.asm["ptx"])
            sass, barriers = sass_counts(kernel.asm["cubin"])
            grid = tuple(grid(bound) if callable(grid) else grid)
            shared = kernel.metadata.shared
            problems = [f"shared {shared} B > {MAX_SHARED}"] if shared > MAX_SHARED else []
            problems += [f"grid axis {a} = {n} > {top}" for a, (n, top) in enumerate(zip(grid, MAX_GRID)) if n > top]
            row.update(status="; ".join(problems) or "ok", shared_kb=round(shared / 1024, 1), regs=regs,
                       spill_bytes=spills, warps=options.num_warps, sass=sass, barriers=barriers,
                       grid="×".join(map(str, grid)))
        except Exception as err:  # a kernel that does not compile is a result
            row.update(status=f"compile error: {type(err).__name__}: {str(err).strip()[:300]}")
        self.rows.append(row)
        print(f"{row['case']:<34} {row['kernel']:<30} {row['status']:<6} regs {row.get('regs', '-')!s:>4} "
              f"spill {row.get('spill_bytes', '-')!s:>5} shared {row.get('shared_kb', '-')} KB grid {row.get('grid', '-')}",
              flush=True)


def window_cases(dtypes, head_dims) -> list[tuple[str, Callable]]:
    cases = []
    for name in ("s2l0", "s3l3"):
        b, h, w, heads = WINDOW_SHAPES[name]
        for dtype in dtypes:
            for d in head_dims:
                q, k, v, grad = (torch.empty(b, h, w, heads, d, dtype=dtype) for _ in range(4))
                table = torch.empty((2 * WINDOW - 1) ** 2, heads)
                label = f"window {name} {_short(dtype)} d{d}"
                cases += [
                    (label, lambda q=q, k=k, v=v, t=table: window._forward(q, k, v, t, WINDOW, WINDOW // 2, 0.25)),
                    (label + " bwd", lambda g=grad, q=q, k=k, v=v, t=table:
                        window._backward(g, q, k, v, t, WINDOW, WINDOW // 2, 0.25)),
                ]
    # A direct call of the backward may pass a float32 gradient for half inputs.
    b, h, w, heads = WINDOW_SHAPES["s3l3"]
    q, k, v = (torch.empty(b, h, w, heads, head_dims[0], dtype=torch.bfloat16) for _ in range(3))
    grad, table = torch.empty(q.shape), torch.empty((2 * WINDOW - 1) ** 2, heads)
    cases.append((f"window s3l3 bf16 d{head_dims[0]} bwd, fp32 grad",
                  lambda: window._backward(grad, q, k, v, table, WINDOW, WINDOW // 2, 0.25)))
    return cases


def row_cases(dtypes, head_dims) -> list[tuple[str, Callable]]:
    cases = []
    for stride, level in ((2, 0), (1, 0)):
        r, heads, w = row_shape(stride, level)
        for dtype in dtypes:
            for d in head_dims:
                q, k, v, do, out = (torch.empty(r, heads, w, d, dtype=dtype) for _ in range(5))
                pq, pk = (torch.empty(heads, 2 * w - 1, d, dtype=torch.float32) for _ in range(2))
                lse = torch.empty(r, heads, w)
                dl = torch.empty(r, w, w)
                label = f"row s{stride}l{level} {_short(dtype)} d{d}"
                cases += [
                    (label, lambda q=q, k=k, v=v, pq=pq, pk=pk: row._attention_forward(q, k, v, pq, pk, 0.25, w, None)),
                    (label + " bwd", lambda q=q, k=k, v=v, pq=pq, pk=pk, do=do, out=out, lse=lse:
                        row._backward(q, k, v, pq, pk, do, out, lse, None, 0.25, w, None)),
                    (label + " logits", lambda q=q, k=k, pq=pq, pk=pk: row._logits_forward(q, k, pq, pk, 0.25, w, "lower")),
                    (label + " logits bwd", lambda q=q, k=k, pq=pq, pk=pk, dl=dl:
                        row._backward(q, k, None, pq, pk, None, None, None, dl, 0.25, w, "lower")),
                ]
    return cases


def sinkhorn_cases() -> list[tuple[str, Callable]]:
    cases = []
    for name, r, n, m in SINKHORN_SHAPES:
        scores, phi = torch.empty(r, n, m), torch.zeros(())
        u, v = torch.empty(r, 11, n + 1), torch.empty(r, 11, m + 1)
        live, grad = torch.empty(r, n, 2, dtype=torch.int32), torch.empty(r, n + 1, m + 1)
        cases.append((f"sinkhorn {name}", lambda s=scores: sinkhorn.sinkhorn_fwd(s, phi, 10)))
        cases.append((f"sinkhorn {name} bwd", lambda u=u, v=v, live=live, g=grad:
                      sinkhorn.sinkhorn_bwd(g, g, phi, u, v, live, 10, torch.float32)))
    return cases


def layer_norm_cases(dtypes) -> list[tuple[str, Callable]]:
    """The model's layer norms (channels 48·2^l, 4C in PatchMerging, C/2 in PatchExpand: 48–768)
    over stride-2 level-0 rows, at every input dtype and, for float32 inputs, also with the
    half-precision output the norms before a Linear write under autocast."""
    cases = []
    for c in (48, 96, 192, 384, 768):
        for dtype in dtypes:
            x, w, b = torch.empty(2 * 272 * 480, c, dtype=dtype), torch.empty(c), torch.empty(c)
            mean, rstd = torch.empty(x.shape[0]), torch.empty(x.shape[0])
            outs = [torch.float32] + [d for d in dtypes if d != torch.float32] * (dtype == torch.float32)
            for out in outs:
                label = f"layer_norm c{c} {_short(dtype)}->{_short(out)}"
                cases.append((label, lambda x=x, w=w, b=b, o=out: layer_norm._forward(x, w, b, 1e-5, o)))
                grad = torch.empty(x.shape, dtype=out)
                cases.append((label + " bwd", lambda g=grad, x=x, w=w, m=mean, r=rstd: layer_norm._backward(g, x, w, m, r)))
            for residual_dtype in dtypes:  # add_layer_norm: the Swin blocks' residual add fused in
                residual = torch.empty(x.shape, dtype=residual_dtype)
                total_dtype = torch.promote_types(dtype, residual_dtype)
                label = f"add_layer_norm c{c} {_short(dtype)}+{_short(residual_dtype)}"
                cases.append((label, lambda x=x, r=residual, w=w, b=b: layer_norm._add_forward(x, r, w, b, 1e-5, r.dtype)))
                total, grad = torch.empty(x.shape, dtype=total_dtype), torch.empty(x.shape, dtype=residual_dtype)
                cases.append((label + " bwd", lambda g=grad, t=total, w=w, m=mean, r=rstd:
                              layer_norm._backward(g, t, w, m, r, grad_total=t)))
    return cases


def conv3x3_cases(dtypes) -> list[tuple[str, Callable]]:
    """The context adjustment layer's convolutions at 960×540 (bench/conv3x3.py's layers)."""
    cases = []
    for name, lead_c, c, o, epilogue, _ in CONV_LAYERS:
        for dtype in dtypes:
            x = torch.empty(1, c, CONV_HEIGHT, CONV_WIDTH, dtype=dtype).contiguous(memory_format=torch.channels_last)
            lead = x.new_empty(1, lead_c, CONV_HEIGHT, CONV_WIDTH) if lead_c else None
            w, b = torch.empty(o, lead_c + c, 3, 3), torch.empty(o)
            residual = x.new_empty(1, o, CONV_HEIGHT, CONV_WIDTH) if epilogue == "residual" else None
            cases.append((f"conv3x3 {name} {_short(dtype)}",
                          lambda x=x, w=w, b=b, r=residual, lead=lead, relu=epilogue == "relu":
                          conv3x3._forward(x, w, b, r, lead, relu)))
    return cases


def linear_cases(dtypes) -> list[tuple[str, Callable]]:
    """The model's linears with their norms and residuals at 960×540, stride 2 (bench/linear.py's
    layers) that the fused kernel serves, with the products in each dtype (a norm's input, the
    stream, float32); the wider ones run the layer norm cases' kernel, then cuBLAS."""
    cases = []
    for name, level, k, n, norm, bias, residual, _ in LINEAR_LAYERS:
        tokens = LEVEL0_TOKENS // 4 ** level
        for dtype in filter(lambda d: linear.fuses(k, d), dtypes):
            x = torch.empty(tokens, k, dtype=torch.float32 if norm else dtype)
            w, b = torch.empty(n, k, dtype=dtype), torch.empty(n, dtype=dtype) if bias else None
            nw, nb = (torch.empty(k), torch.empty(k)) if norm else (None, None)
            r = torch.empty(tokens, n) if residual else None
            cases.append((f"linear {name} {_short(dtype)}", lambda x=x, w=w, b=b, nw=nw, nb=nb, r=r:
                          linear._forward(x, w, b, nw, nb, r, 1e-5)))
    return cases


def mlp_cases(dtypes) -> list[tuple[str, Callable]]:
    """The Swin blocks' MLPs at 960×540, stride 2 (bench/mlp.py's shapes: every level, the three
    presets' hidden widths) that the fused kernel serves, with the float32 residual stream; x in
    the product dtype, or the stream itself with the norm in the prologue."""
    cases = []
    for spec in filter(lambda spec: mlp.fuses(spec["c"], spec["c"]), mlp_specs()):
        t, c, h = spec["tokens"], spec["c"], spec["hidden"]
        params = torch.empty(h, c), torch.empty(h), torch.empty(c, h), torch.empty(c)
        residual = torch.empty(t, c)
        norm = torch.empty(c), torch.empty(c)
        for dtype in dtypes:
            x = torch.empty(t, c, dtype=dtype)
            label = f"mlp {spec['preset']} l{spec['level']} {c}→{h} {_short(dtype)}"
            cases.append((label, lambda x=x, p=params, r=residual, d=dtype: mlp._forward(x, *p, None, None, r, 1e-5, d)))
            # Inference: the second norm in the prologue, on the float32 stream (also the residual).
            cases.append((label + " +LN", lambda p=params, n=norm, r=residual, d=dtype:
                          mlp._forward(r, *p, *n, r, 1e-5, d)))
    return cases


def _short(dtype: torch.dtype) -> str:
    return {torch.bfloat16: "bf16", torch.float16: "fp16", torch.float32: "fp32"}[dtype]


def cases(which: str) -> list[tuple[str, Callable]]:
    if which == "model":
        dtypes, head_dims = (torch.bfloat16, torch.float32), (16,)
    else:
        dtypes, head_dims = (torch.bfloat16, torch.float16, torch.float32), (16, 32, 64)
    return (window_cases(dtypes, head_dims) + row_cases(dtypes, head_dims) + sinkhorn_cases()
            + layer_norm_cases(dtypes) + conv3x3_cases(dtypes) + linear_cases(dtypes) + mlp_cases(dtypes))


def compile_all(which: str) -> list[dict]:
    recorder = Recorder()
    saved_run, saved_props = jit.JITFunction.run, torch.cuda.get_device_properties
    jit.JITFunction.run = lambda fn, *a, grid, warmup, **kw: recorder(fn, *a, grid=grid, warmup=warmup, **kw)
    torch.cuda.get_device_properties = lambda *a, **kw: SimpleNamespace(multi_processor_count=H100_SMS)
    try:
        for label, call in cases(which):
            recorder.case = label
            call()
    finally:
        jit.JITFunction.run, torch.cuda.get_device_properties = saved_run, saved_props
    return recorder.rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", choices=("model", "all"), default="model")
    parser.add_argument("--out", default=None, help="results folder (default bench/results)")
    args = parser.parse_args(argv)
    rows = compile_all(args.cases)
    notes = (f"sm_90a compile of every kernel launch ({args.cases} cases), no GPU: ptxas registers and spill "
             "stores per thread, shared memory per block, SASS instructions and CTA barriers of the whole kernel "
             "(static counts), launch grid.")
    version = ".".join(triton.__version__.split(".")[:2])
    common.write_results(f"sm90_{args.cases}_triton{version}", rows, COLUMNS, args.out, notes)
    failed = [r for r in rows if r["status"] != "ok"]
    print(f"{len(rows)} launches compiled, {len(failed)} failed the checks")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
