"""Writes BENCHMARKS.md and its plots from the model benchmark's JSON files.

    python bench/report.py [--results bench/results]
"""
from __future__ import annotations

import argparse
import json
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
    return f"{row['backend']}{' + compile' if row['compiled'] else ''}"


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


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--results", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args()
    results = Path(args.results)
    inference = load(results, "model_inference")
    if inference is None:
        raise SystemExit(f"no model_inference.json under {results}: run bench/model.py first")
    info = load(results, "model_info") or {}
    env = inference["environment"]
    rows = inference["rows"]
    lines = ["# Benchmarks", "",
             f"Card: **{env.get('card', '?')}**, torch {env.get('torch')}, triton {env.get('triton')}, "
             f"CUDA {env.get('cuda')}, measured {env.get('date')}. Medians of `triton.testing.do_bench`; "
             "peak memory is the allocator's peak during one call beyond what was allocated before it.", "",
             f"Model: AAUformer base, {info.get('parameters', 0) / 1e6:.2f} M parameters.", "",
             "## Inference, 960×540, batch 1", ""]
    gflops = info.get("gflops", {})
    by_stride = {}
    for r in rows:
        by_stride.setdefault(r["stride"], []).append(r)
    table = []
    for stride in sorted(by_stride):
        for r in by_stride[stride]:
            table.append({"stride": stride, "variant": variant(r), "precision": r["precision"],
                          "ms": r.get("ms"), "peak MB": r.get("peak_mb"), "error": r.get("error")})
    lines += [markdown_table(table, ["stride", "variant", "precision", "ms", "peak MB", "error"]), ""]
    if gflops:
        lines += ["FLOPs (torch.utils.flop_counter on the reference path, multiply-adds counted as 2): "
                  + ", ".join(f"stride {s}: {v:.0f} G" for s, v in gflops.items()) + ".", ""]
    lines += ["The paper's Table 7 (**RTX 3090**, not comparable hardware): "
              + ", ".join(f"stride {s}: {t:.2f} s / {m} GB" for s, (t, m) in PAPER_TABLE7.items()) + ".", ""]
    plot_vs_stride(rows, "ms", "latency (ms)", ROOT / "bench" / "results" / "model_latency.png")
    plot_vs_stride(rows, "peak_mb", "peak memory (MB)", ROOT / "bench" / "results" / "model_memory.png")
    lines += ["![latency](bench/results/model_latency.png) ![memory](bench/results/model_memory.png)", ""]
    resolution = load(results, "model_resolution")
    if resolution:
        plot_vs_resolution(resolution["rows"], ROOT / "bench" / "results" / "model_resolution.png")
        lines += ["## Inference vs resolution (bf16, eager)", "",
                  markdown_table(resolution["rows"], ["resolution", "stride", "backend", "ms", "peak_mb", "error"]),
                  "", "![resolution](bench/results/model_resolution.png)", ""]
    training = load(results, "model_training")
    if training:
        lines += ["## One training step (forward, loss, backward, AdamW), bf16 autocast", "",
                  markdown_table(training["rows"], ["stride", "crop", "backend", "ms", "peak_mb", "fits_24gb", "error"]),
                  ""]
    profile = load(results, "model_profile_s2")
    if profile:
        lines += ["## Where the time goes: fused model, stride 2, bf16 inference", "",
                  markdown_table(profile["rows"], ["kernel", "calls", "ms", "share_%"]), ""]
    lines += ["## Reproduce", "", "On one GPU, from the repository root:", "", "```sh",
              "python bench/model.py --out bench/results      # all of the above",
              "python bench/report.py                         # this file and the plots", "```", ""]
    (ROOT / "BENCHMARKS.md").write_text("\n".join(lines))
    print(f"wrote {ROOT / 'BENCHMARKS.md'}")


if __name__ == "__main__":
    main()
