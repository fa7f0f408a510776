"""Command-line entry point: ``aauformer <command>``."""
from __future__ import annotations

import argparse
import sys

from .config import STRIDES


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="aauformer", description="AAUformer stereo matching")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", help="run the model on the bundled motorcycle pair")
    demo.add_argument("-o", "--output_dir", default="demo_output")
    demo.add_argument("--checkpoint", default=None, help="safetensors checkpoint (default: untrained weights)")
    demo.add_argument("--stride", type=int, default=3, choices=STRIDES)
    demo.add_argument("--device", default="cpu")
    demo.add_argument("--backend", default=None, choices=("auto", "torch", "cpp", "triton"))

    args = parser.parse_args(argv)
    if args.command == "demo":
        from .demo import run_demo

        run_demo(args.output_dir, args.checkpoint, args.stride, args.device, args.backend)
    return 0


if __name__ == "__main__":
    sys.exit(main())
