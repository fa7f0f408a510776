"""The tools on CUDA: bf16 training with the default (triton) backend, resume, inference."""
import dataclasses

import numpy as np
import pytest
import torch

import aauformer
from aauformer import train as tr
from aauformer.inference import Predictor
from aauformer.runlog import read_csv_log
from tests.stereo_files import pair

pytestmark = pytest.mark.gpu
TINY_MODEL = {"embed_dim": 16, "num_heads": (1, 2, 4, 8), "cal_blocks": 2}


def test_bf16_training_and_resume_on_cuda(tmp_path):
    cfg = tr.TrainConfig(out=str(tmp_path), model_overrides=TINY_MODEL, synthetic_size=(64, 128),
                         synthetic_disparity=(2.0, 16.0), stride=3, batch_size=2, workers=2, progress=False,
                         steps=4, save_every=2, device="cuda")
    first = tr.train(cfg)
    assert all(np.isfinite(first["losses"]))
    for p in (tmp_path / "checkpoints").glob("step_0000004*"):
        p.unlink()
    tr.train(dataclasses.replace(cfg, resume=str(tmp_path)))
    rows = read_csv_log(tmp_path / "log.csv")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]  # steps 1-2 kept from the first run, 3-4 rerun
    # bf16 and GPU reductions need not be bitwise deterministic; the rerun steps must still agree closely.
    np.testing.assert_allclose([r["total"] for r in rows[2:]], first["losses"][2:], rtol=1e-2)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_predict_on_cuda(precision):
    torch.manual_seed(0)
    model = aauformer.build_model("base", **TINY_MODEL).cuda().eval()
    p = pair(1)
    pred = Predictor(model, stride=3, precision=precision, scale=2.0)(p["left"], p["right"])
    assert pred.disparity.shape == p["left"].shape[:2] and np.isfinite(pred.disparity).all()
    assert ((pred.occlusion >= 0) & (pred.occlusion <= 1)).all()
