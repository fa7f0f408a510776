"""Where a forward (stride 2, 960×540, bf16) and a training step (stride 3, 384×768 crop) of the
fused model spend host and GPU time: torch.profiler tables sorted by self CPU time (the launch
path) and by self CUDA time.

    python bench/profile_host.py --out DIR
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.model import HEIGHT, WIDTH, build, inputs, training_step_fn  # noqa: E402


def profiled(fn, warmup=3):
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        fn()
        torch.cuda.synchronize()
    return prof.key_averages()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    parser.add_argument("--rows", type=int, default=40)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    model = build("triton").eval()
    left, right = inputs(HEIGHT, WIDTH)

    def forward():
        with torch.no_grad(), torch.autocast("cuda", torch.bfloat16):
            model(left, right, 2)

    tables = {"inference_s2": profiled(forward),
              "train_s3": profiled(training_step_fn(build("triton").train(), 3, 384, 768, "bf16"))}
    for name, events in tables.items():
        for key in ("self_cpu_time_total", "self_cuda_time_total"):
            path = args.out / f"profile_host_{name}_{key.split('_')[1]}.txt"
            path.write_text(f"{torch.cuda.get_device_name()}, torch {torch.__version__}\n"
                            + events.table(sort_by=key, row_limit=args.rows))
            print(path)


if __name__ == "__main__":
    main()
