"""Command-line entry point: ``aauformer {train,evaluate,predict,demo,export}`` (also
``python -m aauformer ...``), and the argument types the commands share."""
from __future__ import annotations

import argparse
import ast
import importlib
import os
import sys
from pathlib import Path

COMMANDS = {
    "train": ("train", "train on a data set (synthetic needs no files); torchrun for several GPUs"),
    "evaluate": ("evaluate", "EPE, bad-1/2/3, D1 and occlusion IoU on a data set"),
    "predict": ("predict", "disparity, occlusion, depth and point clouds for your own pairs"),
    "demo": ("demo", "the bundled Middlebury motorcycle pair, beside OpenCV SGBM"),
    "export": ("export", "an ONNX graph for one input size, checked in onnxruntime"),
}


def parse_size(text: str) -> tuple[int, int]:
    """``HxW`` -> (H, W)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 256x512, got {text!r}") from err
    return h, w


def parse_range(text: str) -> tuple[float, float]:
    """``MIN,MAX`` -> (MIN, MAX)."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX, got {text!r}") from err
    return lo, hi


def parse_override(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with VALUE a Python literal (``1,2,4,8`` is a tuple) or else a string."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value


def check_output_file(path: Path, overwrite: bool) -> None:
    """Refuse, before any work, an output file that could not be written or would replace one
    without ``overwrite``."""
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give a file name")
    if path.exists() and not overwrite:
        raise ValueError(f"{path} exists; pass --overwrite to replace it")
    folder = path.absolute().parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"cannot write {path}: {folder} is a file")
    if not os.access(folder, os.W_OK):
        raise ValueError(f"cannot write {path}: {folder} is not writable")


def main(argv=None) -> int:
    """Parse and run one command. Bad input (a missing file, a wrong setting, an unavailable
    device: ``OSError`` or ``ValueError``) ends it with one ``error:`` line and exit code 2."""
    parser = argparse.ArgumentParser(prog="aauformer", description="AAUformer stereo matching")
    commands = parser.add_subparsers(dest="command", required=True)
    modules = {}
    for name, (module, help_text) in COMMANDS.items():
        modules[name] = importlib.import_module(f"aauformer.{module}")
        sub = commands.add_parser(name, help=help_text, description=modules[name].__doc__.split("\n\n")[0])
        modules[name].add_arguments(sub)
    args = parser.parse_args(argv)
    try:
        return modules[args.command].run(args)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def command_main(command: str) -> int:
    """``python -m aauformer.<command> ARGS`` (and ``torchrun -m``): ``aauformer <command> ARGS``."""
    return main([command, *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
