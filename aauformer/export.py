"""``aauformer export``: the model as an ONNX graph for one input size, checked in onnxruntime.

    aauformer export --checkpoint model.safetensors --size 544x960 --stride 3 -o aauformer.onnx

The graph takes the left and right images as float32 ``[N, 3, H, W]`` RGB in [0, 255] (the
ImageNet normalisation is part of it) and returns ``disparity`` and ``occlusion`` ``[N, H, W]``
(left view, pixels; occlusion probability). H and W are fixed at export time: the padding to the
window grid and the attention row width follow from them, so export once per resolution. The
graph is traced from the ``torch`` backend (the fused backends are custom ops that ONNX does
not know); the same weights run under every backend. Needs the ``onnx`` and ``onnxscript``
packages; ``onnxruntime``, when installed, checks the graph against PyTorch on random images.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from .cli import check_output_file, command_main, parse_size
from .config import STRIDES
from .imaging import normalize
from .inference import load_model
from .model import AAUformer

OPSET = 18
INPUT_NAMES = ("left", "right")
OUTPUT_NAMES = ("disparity", "occlusion")


class ExportedStereo(torch.nn.Module):
    """[0, 255] RGB pairs -> (disparity, occlusion) at one attention stride."""

    def __init__(self, model: AAUformer, stride: int):
        super().__init__()
        self.model, self.stride = model, stride

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        out = self.model(normalize(left), normalize(right), stride=self.stride)
        return out["disp"], out["occ"]


def export_onnx(model: AAUformer, path: Path, height: int, width: int, stride: int, batch: int = 1) -> Path:
    """Write the ONNX graph of ``model`` (its weights under the ``torch`` backend) to ``path``."""
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as err:
        raise ValueError(f"ONNX export needs the onnx and onnxscript packages ({err.name} is missing)") from err
    reference = AAUformer(dataclasses.replace(model.cfg, backend="torch"))
    reference.load_state_dict(model.state_dict())
    wrapped = ExportedStereo(reference.cpu(), stride).eval()
    example = tuple(torch.zeros(batch, 3, height, width) for _ in INPUT_NAMES)
    with torch.no_grad():
        # One self-contained file: the weights (tens of MB) are far below ONNX's 2 GB limit.
        torch.onnx.export(wrapped, example, str(path), dynamo=True, opset_version=OPSET, external_data=False,
                          input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES), verbose=False)
    return path


def check_onnx(model: AAUformer, path: Path, height: int, width: int, stride: int, batch: int = 1,
               seed: int = 0) -> float:
    """Largest |disparity difference| (px) between onnxruntime and PyTorch on a random batch."""
    import onnxruntime

    gen = torch.Generator().manual_seed(seed)
    left, right = (torch.rand(batch, 3, height, width, generator=gen) * 255 for _ in INPUT_NAMES)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    disparity, _ = session.run(list(OUTPUT_NAMES), {"left": left.numpy(), "right": right.numpy()})
    with torch.no_grad():
        expected, _ = ExportedStereo(model.cpu(), stride).eval()(left, right)
    return float(np.abs(disparity - expected.numpy()).max())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", default="aauformer.onnx", help="ONNX file to write")
    parser.add_argument("--checkpoint", default=None, help="safetensors checkpoint (default: untrained weights)")
    parser.add_argument("--model", default="base", choices=("base", "middle", "large"),
                        help="model size without a checkpoint")
    parser.add_argument("--size", type=parse_size, required=True, metavar="HxW", help="input height x width")
    parser.add_argument("--stride", type=int, default=3, choices=STRIDES, help="attention stride")
    parser.add_argument("--batch", type=int, default=1, help="batch size of the graph")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    parser.add_argument("--no_check", dest="check", action="store_false",
                        help="skip the onnxruntime comparison against PyTorch")


def run(args: argparse.Namespace) -> int:
    path = Path(args.output)
    height, width = args.size
    check_output_file(path, args.overwrite)
    if min(height, width) < 16 or args.batch < 1:
        raise ValueError(f"need H, W >= 16 and --batch >= 1, got {height}x{width}, batch {args.batch}")
    model, trained = load_model(args.checkpoint, torch.device("cpu"), "torch", args.model)
    print(f"exporting AAUformer ({'trained' if trained else 'UNTRAINED weights'}) at {height}x{width}, "
          f"stride {args.stride}, batch {args.batch}, opset {OPSET} -> {path}", file=sys.stderr)
    path.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(model, path, height, width, args.stride, args.batch)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MB)")
    if args.check:
        try:
            error = check_onnx(model, path, height, width, args.stride, args.batch)
        except ImportError:
            print("onnxruntime is not installed: the graph was not checked", file=sys.stderr)
            return 0
        print(f"onnxruntime vs PyTorch on random pairs: max |disparity difference| {error:.2e} px")
        if not error < 1e-2:
            print("error: the ONNX graph does not reproduce the model", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(command_main("export"))
