"""The tools on CUDA: bf16 training with the default (triton) backend, resume, inference."""
import dataclasses

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import aauformer
from aauformer import train as tr
from aauformer.inference import Predictor, autocast_weights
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


@pytest.mark.parametrize("backend", ["triton", "torch"])
def test_autocast_weights_match_the_model_on_cuda(backend):
    """bf16 weights cast once give the model's bf16-autocast outputs on CUDA (same kernels, same
    inputs), at a size where every kernel path of the model runs."""
    torch.manual_seed(0)
    model = aauformer.build_model("base", backend=backend).cuda().eval()
    for p in model.parameters():  # non-trivial values everywhere (zero-initialised biases too)
        p.data.add_(torch.randn_like(p) * 0.02)
    copy = autocast_weights(model, torch.bfloat16)
    left, right = (torch.rand(1, 3, 96, 160, device="cuda") for _ in range(2))
    with torch.no_grad(), torch.autocast("cuda", torch.bfloat16):
        expected, got = model(left, right, 2), copy(left, right, 2)
    for key in ("disp", "occ", "log_plan"):
        torch.testing.assert_close(got[key], expected[key], rtol=0, atol=0, msg=key)


@pytest.mark.parametrize("backend", ["triton", "torch"])  # torch: the reference path must be capturable too
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_graph_replay_matches_eager(precision, backend):
    torch.manual_seed(0)
    model = aauformer.build_model("base", backend=backend, **TINY_MODEL).cuda().eval()
    runner = aauformer.CudaGraphForward(model, max_graphs=2)
    dtype = {"fp32": None, "bf16": torch.bfloat16}[precision]
    # Same kernels either way; the margin only covers a library picking another algorithm in the graph.
    tol = {"fp32": 1e-4, "bf16": 2e-2}[precision]

    def run(fn, left, right, stride):
        with torch.no_grad(), torch.autocast("cuda", dtype or torch.float32, enabled=dtype is not None):
            return fn(left, right, stride)

    sizes = [(2, 48, 80, 3), (1, 64, 96, 2), (2, 48, 80, 3)]  # the third reuses the first capture
    for n, h, w, stride in sizes:
        left, right = (torch.randn(n, 3, h, w, device="cuda") for _ in range(2))
        expected = run(model, left, right, stride)
        replayed = run(runner, left, right, stride)
        again = run(runner, left.flip(-1), right.flip(-1), stride)  # new inputs through the same graph
        for key in ("disp", "occ", "log_plan"):
            torch.testing.assert_close(replayed[key], expected[key], rtol=tol, atol=tol)
        torch.testing.assert_close(again["disp"], run(model, left.flip(-1), right.flip(-1), stride)["disp"],
                                   rtol=tol, atol=tol)
        assert replayed["disp"].data_ptr() != again["disp"].data_ptr()  # results are copies, not the graph's buffers
    assert runner.captures == 2


def test_predictor_with_cuda_graph_matches_without():
    torch.manual_seed(0)
    model = aauformer.build_model("base", **TINY_MODEL).cuda().eval()
    p = pair(1)
    plain = Predictor(model, stride=3, precision="bf16")(p["left"], p["right"])
    graphed = Predictor(model, stride=3, precision="bf16", cuda_graph=True)
    for _ in range(2):
        pred = graphed(p["left"], p["right"])
        np.testing.assert_allclose(pred.disparity, plain.disparity, rtol=2e-2, atol=2e-2)
        np.testing.assert_allclose(pred.occlusion, plain.occlusion, rtol=2e-2, atol=2e-2)
    assert graphed.graphed["forward"].captures == 1


def test_cuda_graph_cache_evicts_the_least_recent_size():
    torch.manual_seed(0)
    model = aauformer.build_model("base", **TINY_MODEL).cuda().eval()
    runner = aauformer.CudaGraphForward(model, max_graphs=1, outputs=("disp",))
    pairs = {size: [torch.randn(1, 3, *size, device="cuda") for _ in range(2)] for size in ((48, 80), (64, 96))}
    with torch.no_grad():
        for size in ((48, 80), (64, 96), (48, 80)):  # the third call recaptures the evicted size
            out = runner(*pairs[size], 3)
            assert set(out) == {"disp"}
            torch.testing.assert_close(out["disp"], model(*pairs[size], 3)["disp"], rtol=1e-4, atol=1e-4)
    assert runner.captures == 3


@pytest.mark.parametrize("backend,precision", [("triton", "fp32"), ("torch", "fp32"), ("triton", "bf16")])
def test_cuda_graph_train_step_matches_eager(backend, precision):
    """Five AdamW steps with the forward, loss and backward (recomputing, under bf16 autocast
    without its cache) replayed from a graph: the same losses, gradient norms and weights as
    eager steps from the same start (the same kernels)."""
    criterion = aauformer.AAUformerLoss()
    batches = [{"left": torch.randn(2, 3, 48, 96, device="cuda"), "right": torch.randn(2, 3, 48, 96, device="cuda"),
                "disp": torch.rand(2, 48, 96, device="cuda") * 12 + 1} for _ in range(5)]

    def trained(graphed):
        torch.manual_seed(0)
        model = aauformer.build_model("base", backend=backend, **TINY_MODEL).cuda().train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)

        def gradients(batch):
            with torch.autocast("cuda", torch.bfloat16, enabled=precision == "bf16", cache_enabled=not graphed):
                out = model(batch["left"], batch["right"], 3)
            loss = criterion(out, batch["disp"])["total"]
            loss.backward()
            return loss, torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)

        step = aauformer.CudaGraphTrainStep(gradients, model.parameters()) if graphed else gradients
        history = []
        for batch in batches:
            opt.zero_grad(set_to_none=True)  # after the capture the runner puts its gradients back
            loss, norm = step(batch)
            history.append((loss.item(), norm.item()))
            opt.step()
        return history, model

    (eager, eager_model), (graphed, graphed_model) = trained(False), trained(True)
    # Same kernels; the margin covers cuDNN weight-gradient algorithms that add in any order
    # (AdamW turns a tiny gradient's sign into a step of lr = 1e-3: in bf16 one weight in ~10⁵
    # differed by 2.3e-3 on an H100, a different one in each run; the losses and gradient
    # norms catch a graph that replays wrongly).
    np.testing.assert_allclose(graphed, eager, rtol={"fp32": 1e-3, "bf16": 1e-2}[precision])
    for (name, a), b in zip(eager_model.named_parameters(), graphed_model.parameters()):
        torch.testing.assert_close(b, a, rtol=1e-3, atol={"fp32": 2e-4, "bf16": 1e-2}[precision],
                                   msg=lambda text, name=name: f"{name}: {text}")


def test_cuda_graph_train_step_refuses_another_input_size():
    model = aauformer.build_model("base", **TINY_MODEL).cuda().train()

    def gradients(batch):
        model(batch["left"], batch["right"], 3)["disp"].mean().backward()

    step = aauformer.CudaGraphTrainStep(gradients, model.parameters(), warmup=1)
    batch = {"left": torch.randn(1, 3, 48, 96, device="cuda"), "right": torch.randn(1, 3, 48, 96, device="cuda")}
    step(batch)
    step(batch)  # the capture
    with pytest.raises(ValueError, match=r"batch\['left'\] is \(1, 3, 64, 96\).*captured step's \(1, 3, 48, 96\)"):
        step({k: torch.randn(1, 3, 64, 96, device="cuda") for k in batch})


def test_training_with_cuda_graph_matches_eager(tmp_path, monkeypatch):
    """``--cuda_graph`` captures at step 3 and gives the eager run's losses, gradient norms and
    final weights."""
    runners = []

    class Recorded(aauformer.CudaGraphTrainStep):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            runners.append(self)

    monkeypatch.setattr(tr, "CudaGraphTrainStep", Recorded)
    cfg = tr.TrainConfig(model_overrides=TINY_MODEL, synthetic_size=(64, 128), synthetic_disparity=(2.0, 16.0),
                         stride=3, batch_size=2, workers=0, progress=False, steps=6, save_every=6, device="cuda",
                         precision="fp32", lr=1e-3, head_lr=1e-3)
    eager = tr.train(dataclasses.replace(cfg, out=str(tmp_path / "eager")))
    graphed = tr.train(dataclasses.replace(cfg, out=str(tmp_path / "graphed"), cuda_graph=True))
    assert len(runners) == 1 and runners[0].captured and runners[0].calls == 6
    np.testing.assert_allclose(graphed["losses"], eager["losses"], rtol=1e-3)
    norms = [[row["grad_norm"] for row in read_csv_log(out / "log.csv")] for out in (eager["out"], graphed["out"])]
    np.testing.assert_allclose(norms[1], norms[0], rtol=1e-3)
    eager_weights, graphed_weights = load_file(eager["checkpoint"]), load_file(graphed["checkpoint"])
    for name, weight in eager_weights.items():
        torch.testing.assert_close(graphed_weights[name], weight, rtol=1e-3, atol=2e-4, msg=name)
