"""ONNX export: the graph reproduces the PyTorch model in onnxruntime; the command refuses bad input."""
import re

import numpy as np
import pytest
import torch

import aauformer
from aauformer import export
from aauformer.cli import main

pytest.importorskip("onnx")
pytest.importorskip("onnxscript")
onnxruntime = pytest.importorskip("onnxruntime")

TINY = dict(embed_dim=16, num_heads=(1, 2, 4, 8), cal_blocks=2)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = aauformer.build_model("base", backend="cpp", **TINY)  # exported through the torch backend anyway
    return str(aauformer.save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"))


@pytest.mark.filterwarnings("ignore:`isinstance\\(treespec, LeafSpec\\)` is deprecated")
def test_exported_graph_matches_the_model(tmp_path, checkpoint, capsys):
    path = tmp_path / "tiny.onnx"
    args = ["export", "--checkpoint", checkpoint, "--size", "37x53", "--stride", "4", "--batch", "2", "-o", str(path)]
    assert main(args) == 0
    assert "max |disparity difference|" in capsys.readouterr().out
    assert [p.name for p in tmp_path.iterdir()] == ["tiny.onnx"]  # weights inside, no external data file
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["left", "right"]
    assert [o.shape for o in session.get_outputs()] == [[2, 37, 53], [2, 37, 53]]
    gen = torch.Generator().manual_seed(1)
    left, right = (torch.rand(2, 3, 37, 53, generator=gen) * 255 for _ in range(2))
    disparity, occlusion = session.run(None, {"left": left.numpy(), "right": right.numpy()})
    model = aauformer.load_checkpoint(checkpoint, backend="torch").eval()
    with torch.no_grad():
        out = model(aauformer.imaging.normalize(left), aauformer.imaging.normalize(right), stride=4)
    np.testing.assert_allclose(disparity, out["disp"].numpy(), atol=1e-3)
    np.testing.assert_allclose(occlusion, out["occ"].numpy(), atol=1e-4)

    assert main(args) == 2  # the file exists now
    assert "exists; pass --overwrite" in capsys.readouterr().err


def test_export_refuses_bad_sizes_and_missing_checkpoints(tmp_path, capsys):
    assert main(["export", "--size", "8x64", "-o", str(tmp_path / "a.onnx")]) == 2
    assert "need H, W >= 16" in capsys.readouterr().err
    assert main(["export", "--size", "32x64", "--checkpoint", str(tmp_path / "none.safetensors"),
                 "-o", str(tmp_path / "b.onnx")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
    (tmp_path / "dir.onnx").mkdir()
    (tmp_path / "file").write_text("")
    for output, message in ((tmp_path / "dir.onnx", "dir.onnx is a folder; give a file name"),
                            (tmp_path / "file" / "c.onnx", f"cannot write .*c.onnx: {tmp_path / 'file'} is a file")):
        assert main(["export", "--size", "32x64", "-o", str(output), "--overwrite"]) == 2
        assert re.search(message, capsys.readouterr().err)
