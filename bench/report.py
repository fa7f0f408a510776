"""Writes BENCHMARKS.md and its plots from the model benchmark's JSON files.

    python bench/report.py [--results bench/results]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.common import markdown_table  # noqa: E402
from bench.model import PAPER_TABLE7  # noqa: E402


def load(results: Path, name: str):
    path = results / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def variant(row) -> str:
    return f"{row['backend']}{' + compile' if row['compiled'] else ''}{' + CUDA graph' if row.get('graphed') else ''}"


def plot_vs_stride(rows, key, ylabel, path):
    fig, ax = plt.subplots(figsize=(6, 4))
    for precision in ("fp32", "bf16"):
        for name in sorted({variant(r) for r in rows}):
            pts = sorted((r["stride"], r[key]) for r in rows
                         if variant(r) == name and r["precision"] == precision and key in r)
            if pts:
                ax.plot(*zip(*pts), marker="o", linestyle="-" if precision == "bf16" else "--",
                        label=f"{name}, {precision}")
    ax.set_xlabel("attention stride")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    ax.set_xticks([1, 2, 3, 4])
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"AAUformer base, 960×540, batch 1 ({ylabel})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_vs_resolution(rows, path):
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for key, ax, label in (("ms", axes[0], "latency (ms)"), ("peak_mb", axes[1], "peak memory (MB)")):
        for backend in sorted({r["backend"] for r in rows}):
            for stride in (2, 3):
                pts = [(int(r["resolution"].split("x")[0]) * int(r["resolution"].split("x")[1]) / 1e6, r[key])
                       for r in rows if r["backend"] == backend and r["stride"] == stride and key in r]
                if pts:
                    ax.plot(*zip(*sorted(pts)), marker="o", label=f"{backend}, stride {stride}")
        ax.set_xlabel("megapixels")
        ax.set_ylabel(label)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("bf16 inference vs input size (eager)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def find(rows, graphed=False, cudnn_benchmark=False, compiled=False, **match):
    """The first row whose fields equal ``match`` and that has a timing (rows without a
    CUDA-graph, cudnn.benchmark or compile field count as neither)."""
    return next((r for r in rows if all(r.get(k) == v for k, v in match.items())
                 and bool(r.get("graphed")) == graphed and bool(r.get("cudnn_benchmark")) == cudnn_benchmark
                 and bool(r.get("compiled")) == compiled and "ms" in r), None)


def ratio_row(target, measured, goal, met):
    return {"target": target, "measured": measured, "goal": goal,
            "met": "not measured" if met is None else ("yes" if met else "NO")}


def _gradients_note(fused, eager) -> str:
    """How a training memory ratio reads when its rows' peaks leave the gradients out (rows
    measured before the benchmark counted them)."""
    if not (fused and eager):
        return ""
    return "" if fused.get("gradients_in_peak") and eager.get("gradients_in_peak") else " (gradients not counted)"


def target_rows(inference, training) -> list[dict]:
    """The whole-model targets of the fused-model issue, from the measured rows."""
    rows = []
    ours = find(inference, stride=2, backend="triton", compiled=False, precision="bf16")
    eager = find(inference, stride=2, backend="torch", compiled=False, precision="bf16")
    compiled = find(inference, stride=2, backend="torch", compiled=True, precision="bf16")
    graphed = find(inference, stride=2, backend="triton", compiled=False, precision="bf16", graphed=True)
    both = find(inference, stride=2, backend="triton", compiled=True, precision="bf16", graphed=True)
    compiled_graphed = find(inference, stride=2, backend="torch", compiled=True, precision="bf16", graphed=True)
    for name, fused, base, goal in (("s2 bf16 speed-up vs reference eager", ours, eager, 8),
                                    ("s2 bf16 speed-up vs reference eager, fused in a CUDA graph", graphed, eager, 8),
                                    ("s2 bf16 speed-up vs reference eager, fused + compile in a CUDA graph", both, eager, 8),
                                    ("s2 bf16 speed-up vs reference + compile", ours, compiled, 3),
                                    ("s2 bf16 speed-up vs reference + compile, fused in a CUDA graph", graphed, compiled, 3),
                                    ("s2 bf16 speed-up vs reference + compile, fused + compile in a CUDA graph",
                                     both, compiled, 3),
                                    ("s2 bf16 speed-up vs reference + compile in a CUDA graph, fused + compile in a CUDA graph",
                                     both, compiled_graphed, 3)):
        value = base["ms"] / fused["ms"] if fused and base else None
        rows.append(ratio_row(name, f"{value:.2f}×" if value else "", f"≥ {goal}×", None if value is None else value >= goal))
    value = eager["peak_mb"] / ours["peak_mb"] if ours and eager else None
    rows.append(ratio_row("s2 bf16 peak memory, reference eager / fused", f"{value:.2f}×" if value else "", "≥ 4×",
                          None if value is None else value >= 4))
    for precision in ("bf16", "fp32"):
        s1 = find(inference, stride=1, backend="triton", compiled=False, precision=precision)
        rows.append(ratio_row(f"s1 {precision} peak memory, fused", f"{s1['peak_mb'] / 1024:.2f} GB" if s1 else "",
                              "< 8 GB", None if s1 is None else s1["peak_mb"] < 8192))
    ours = find(training, stride=3, backend="triton")
    eager = find(training, stride=3, backend="torch")
    both = ours and eager
    speed = eager["ms"] / ours["ms"] if both else None
    memory = eager["peak_mb"] / ours["peak_mb"] if both else None
    rows.append(ratio_row("training step s3 speed-up vs reference eager", f"{speed:.2f}×" if both else "", "≥ 4×",
                          None if speed is None else speed >= 4))
    rows.append(ratio_row(f"training step s3 peak memory, reference / fused{_gradients_note(ours, eager)}",
                          f"{memory:.2f}×" if both else "",
                          "≥ 3×", None if memory is None else memory >= 3))
    for variant, fused in (("fused in a CUDA graph", find(training, stride=3, backend="triton", graphed=True)),
                           ("fused + compile", find(training, stride=3, backend="triton", compiled=True))):
        speed = eager["ms"] / fused["ms"] if fused and eager else None
        memory = eager["peak_mb"] / fused["peak_mb"] if fused and eager else None
        rows.append(ratio_row(f"training step s3 speed-up vs reference eager, {variant}",
                              f"{speed:.2f}×" if speed else "", "≥ 4×", None if speed is None else speed >= 4))
        rows.append(ratio_row(f"training step s3 peak memory, reference eager / {variant}{_gradients_note(fused, eager)}",
                              f"{memory:.2f}×" if memory else "", "≥ 3×", None if memory is None else memory >= 3))
    return rows


CATEGORY_PROFILES = (("s2", "fused"), ("compiled_triton_s2", "fused + compile"), ("compiled_torch_s2", "reference + compile"))


def category_section(results: Path) -> list[str]:
    """GPU ms per kernel category of the stride-2 bf16 inference profiles present, side by side."""
    profiles = [(title, load(results, f"model_profile_categories_{name}")) for name, title in CATEGORY_PROFILES]
    profiles = [(title, {r["category"]: r["ms"] for r in data["rows"]}) for title, data in profiles if data]
    if not profiles:
        return []
    categories = list(dict.fromkeys(c for _, ms in profiles for c in ms))
    rows = [{"category": c, **{title: ms[c] for title, ms in profiles if c in ms}} for c in categories]
    return ["## Where the time goes by kernel category: stride 2, bf16 inference, GPU ms", "",
            markdown_table(rows, ["category"] + [title for title, _ in profiles]), ""]


def kernel_sections(results: Path) -> list[str]:
    """The kernel benchmarks' own tables, where they were run."""
    lines = []
    for name, title in (("window_attention", "Window attention"), ("row_attention", "Row attention and row_logits"),
                        ("sinkhorn", "Sinkhorn"), ("cpu", "CPU: the cpp backend against the reference")):
        table = results / f"{name}.md"
        if table.exists():
            body = table.read_text().split("\n", 1)[1].strip()  # drop the file's own title
            lines += [f"## {title}", "", body, ""]
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", default=str(ROOT / "bench" / "results"))
    parser.add_argument("--output", default=str(ROOT / "BENCHMARKS.md"))
    parser.add_argument("--note", default="", help="a paragraph under the title: what the run left out, "
                        "what changed after it")
    args = parser.parse_args(argv)
    results, output = Path(args.results).resolve(), Path(args.output).resolve()
    inference = load(results, "model_inference")
    if inference is None:
        raise SystemExit(f"no model_inference.json under {results}: run bench/model.py first")
    info = load(results, "model_info") or {}
    env = inference["environment"]
    rows = inference["rows"]
    training = load(results, "model_training")
    training_rows = training["rows"] if training else []

    def link(path: Path) -> str:
        return os.path.relpath(path, output.parent)

    lines = ["# Benchmarks", "",
             f"Card: **{env.get('card', '?')}**, torch {env.get('torch')}, triton {env.get('triton')}, "
             f"CUDA {env.get('cuda')}, measured {env.get('date')}. Medians of `triton.testing.do_bench`; "
             "peak memory is the allocator's peak during one call beyond what was allocated before it.", ""]
    if args.note:
        lines += [args.note, ""]
    if info.get("parameters"):
        lines += [f"Model: AAUformer base, {info['parameters'] / 1e6:.2f} M parameters.", ""]
    lines += ["## Targets", "", markdown_table(target_rows(rows, training_rows), ["target", "measured", "goal", "met"]), "",
              "## Inference, 960×540, batch 1", ""]
    table = [{"stride": r["stride"], "variant": variant(r), "precision": r["precision"], "ms": r.get("ms"),
              "peak MB": r.get("peak_mb"), "error": r.get("error")} for r in sorted(rows, key=lambda r: r["stride"])]
    lines += [markdown_table(table, ["stride", "variant", "precision", "ms", "peak MB", "error"]), ""]
    gflops = info.get("gflops", {})
    if gflops:
        lines += ["FLOPs (torch.utils.flop_counter on the reference path, multiply-adds counted as 2): "
                  + ", ".join(f"stride {s}: {v:.0f} G" for s, v in gflops.items()) + ".", ""]
    lines += ["The paper's Table 7 (**RTX 3090**, not comparable hardware): "
              + ", ".join(f"stride {s}: {t:.2f} s / {m} GB" for s, (t, m) in PAPER_TABLE7.items()) + ".", ""]
    plot_vs_stride(rows, "ms", "latency (ms)", results / "model_latency.png")
    plot_vs_stride(rows, "peak_mb", "peak memory (MB)", results / "model_memory.png")
    lines += [f"![latency]({link(results / 'model_latency.png')}) ![memory]({link(results / 'model_memory.png')})", ""]
    resolution = load(results, "model_resolution")
    if resolution:
        plot_vs_resolution(resolution["rows"], results / "model_resolution.png")
        lines += ["## Inference vs resolution (bf16, eager)", "",
                  markdown_table(resolution["rows"], ["resolution", "stride", "backend", "ms", "peak_mb", "error"]),
                  "", f"![resolution]({link(results / 'model_resolution.png')})", ""]
    if training_rows:
        lines += ["## One training step (forward, loss, backward, AdamW), bf16 autocast", "",
                  markdown_table(training_rows, ["stride", "crop", "backend", "cudnn_benchmark", "graphed", "compiled", "ms",
                                                 "peak_mb", "fits_24gb", "error"]), ""]
    profile = load(results, "model_profile_s2")
    if profile:
        lines += ["## Where the time goes: fused model, stride 2, bf16 inference", "",
                  markdown_table(profile["rows"], ["kernel", "calls", "ms", "share_%"]), ""]
    lines += category_section(results)
    lines += kernel_sections(results)
    lines += ["## Reproduce", "", "From the repository root:", "", "```sh",
              "bash bench/gpu_all.sh bench/results   # on one GPU: extension, GPU tests, kernel and model benchmarks",
              "python bench/cpu.py                   # on a CPU machine: the cpp backend against the reference",
              "python bench/report.py                # this file and its plots", "```", ""]
    output.write_text("\n".join(lines))
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
