"""The command line end to end: predict, evaluate, demo."""
import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import aau_kernels as ak
import aauformer
from aauformer import evaluate, io
from aauformer.cli import main
from aauformer.data import SyntheticConfig
from aauformer.inference import Predictor, autocast_weights, band_weights, row_bands
from aauformer.model import Prediction
from aauformer.swin import PatchEmbed
from aauformer.predict import output_stems
from tests.stereo_files import pair, write_pfm, write_png

ROOT = Path(__file__).resolve().parent.parent
MIDDLEBURY_CALIB = "cam0=[80 0 19.5; 0 80 11.5; 0 0 1]\ncam1=[80 0 21.5; 0 80 11.5; 0 0 1]\ndoffs=2\nbaseline=120\n"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = aauformer.build_model("base", embed_dim=16, num_heads=(1, 2, 4, 8), cal_blocks=2)
    return str(aauformer.save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"))


def evaluate_args(*argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    return parser.parse_args(argv)


def scenes(root: Path, names, calib=True):
    """Middlebury-style folders ``<scene>/im0.png, im1.png[, calib.txt]`` of synthetic pairs."""
    for i, name in enumerate(names):
        p = pair(70 + i)
        write_png(root / name / "im0.png", p["left"])
        write_png(root / name / "im1.png", p["right"])
        if calib:
            (root / name / "calib.txt").write_text(MIDDLEBURY_CALIB)


def test_output_stems_avoid_collisions():
    lefts = [Path("mb/Piano/im0.png"), Path("mb/Piano/im0.jpg"), Path("kitti/a/000000_10.png"),
             Path("kitti/b/000000_10.png"), Path("x/left.png"), Path("y/pic.png")]
    assert output_stems(lefts) == ["Piano_1", "Piano_2", "a_000000_10", "b_000000_10", "x", "pic"]
    # a numbered name never takes the name of another image
    assert output_stems([Path("x/left.png"), Path("x/im0.png"), Path("y/x_1.png")]) == ["x_2", "x_3", "x_1"]


def test_predict_end_to_end(tmp_path, checkpoint, capsys):
    scenes(tmp_path / "data", ["Adirondack", "Jadeplant"])
    out = tmp_path / "out"
    code = main(["predict", "-l", str(tmp_path / "data" / "*" / "im0.png"), "-r", str(tmp_path / "data" / "*" / "im1.png"),
                 "-o", str(out), "--checkpoint", checkpoint, "--stride", "4", "--device", "cpu", "--backend", "torch",
                 "--calib", "auto"])
    assert code == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(f"{scene}{suffix}" for scene in ("Adirondack", "Jadeplant") for suffix in
                           ("_disp.png", ".npy", ".pfm", "_disp16.png", "_occ.png", "_depth.npy", ".ply"))
    disp = np.load(out / "Adirondack.npy")
    assert disp.shape == (24, 40) and disp.dtype == np.float32
    np.testing.assert_array_equal(io.read_pfm(out / "Adirondack.pfm"), disp)
    png16 = io.read_disparity(out / "Adirondack_disp16.png")
    positive = disp > 0
    np.testing.assert_allclose(png16[positive], disp[positive], atol=1 / 512 + 1e-6)
    assert (png16[~positive] == 0).all()
    assert io.read_image(out / "Adirondack_disp.png").shape == (24, 40, 3)
    # depth in metres from calib.txt: 0.120 m * 80 px / (d + 2 px)
    depth = np.load(out / "Adirondack_depth.npy")
    np.testing.assert_allclose(depth[positive], 0.120 * 80 / (disp[positive] + 2), rtol=1e-5)
    points, colors = io.read_ply(out / "Adirondack.ply")
    assert len(points) <= positive.sum() and len(points) == len(colors)
    assert np.isfinite(points).all() and (points[:, 2] > 0).all()
    assert "UNTRAINED" not in capsys.readouterr().err


def test_predict_reports_bad_pairs_and_processes_the_rest(tmp_path, checkpoint, capsys):
    data = tmp_path / "data"
    scenes(data, ["good", "narrow", "broken"], calib=False)
    p = pair(99)
    write_png(data / "narrow" / "im1.png", p["right"][:, :-3])
    (data / "broken" / "im0.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    lefts = [str(data / s / "im0.png") for s in ("good", "narrow", "broken", "missing")]
    rights = [str(data / s / "im1.png") for s in ("good", "narrow", "broken", "missing")]
    code = main(["predict", "-l", *lefts, "-r", *rights, "-o", str(out), "--checkpoint", checkpoint,
                 "--stride", "4", "--device", "cpu", "--save", "npy"])
    assert code == 1
    err = capsys.readouterr().err
    assert "is 40x24 but right image" in err
    assert "not a readable image" in err
    assert "missing/im0.png does not exist" in err
    assert "3 of 4 pairs failed" in err
    assert sorted(p.name for p in out.iterdir()) == ["good.npy"]


def test_predict_never_overwrites_inputs(tmp_path, checkpoint, capsys):
    p = pair(5)
    left = write_png(tmp_path / "c.png", p["left"])
    right = write_png(tmp_path / "c_disp.png", p["right"])  # the name of c's colour disparity output
    before = right.read_bytes()
    code = main(["predict", "-l", str(left), "-r", str(right), "-o", str(tmp_path), "--checkpoint", checkpoint,
                 "--stride", "4", "--device", "cpu"])
    assert code == 1 and "refusing to overwrite input" in capsys.readouterr().err
    assert right.read_bytes() == before
    code = main(["predict", "-l", str(left), "-r", str(right), "-o", str(left), "--checkpoint", checkpoint,
                 "--device", "cpu"])
    assert code == 2 and f"output folder {left} is an existing file" in capsys.readouterr().err
    write_png(tmp_path / "left" / "c.png", p["left"])
    write_png(tmp_path / "right" / "c.png", p["right"])
    code = main(["predict", "-l", str(tmp_path / "left"), "-r", str(tmp_path / "right"), "-o", str(tmp_path / "left"),
                 "--checkpoint", checkpoint, "--device", "cpu"])
    assert code == 2 and "is an input folder" in capsys.readouterr().err
    assert [p.name for p in (tmp_path / "left").iterdir()] == ["c.png"]


def test_predict_argument_errors(tmp_path, checkpoint, capsys):
    scenes(tmp_path, ["a", "b"], calib=False)
    common = ["-o", str(tmp_path / "o"), "--checkpoint", checkpoint, "--device", "cpu"]
    assert main(["predict", "-l", str(tmp_path / "*" / "im0.png"), "-r", str(tmp_path / "a" / "im1.png"), *common]) == 2
    assert "2 left images but 1 right images" in capsys.readouterr().err
    args = ["predict", "-l", str(tmp_path / "a" / "im0.png"), "-r", str(tmp_path / "a" / "im1.png"), *common]
    assert main([*args, "--save", "ply"]) == 2
    assert "need --calib" in capsys.readouterr().err
    assert main([*args, "--focal", "100"]) == 2
    assert "--focal and --baseline go together" in capsys.readouterr().err
    for option in ("--scale", "--max_size"):
        assert main([*args, option, "0"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {option[2:]} must be positive, got 0") and "pairs failed" not in err
    assert main([*args, "--device", "gpu"]) == 2
    assert "unknown device 'gpu'; use auto, cpu, cuda or cuda:N" in capsys.readouterr().err
    assert main([*args, "--cuda_graph"]) == 2
    assert "CUDA graphs need a model on a CUDA device, this one is on cpu" in capsys.readouterr().err
    for option in ("--max_disp", "--max_depth"):
        assert main([*args, option, "0"]) == 2
        assert f"error: {option} must be > 0, got 0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # no run above left an output folder behind


class ConstantModel(torch.nn.Module):
    """Predicts disparity 5 px and occlusion 0.25 at whatever size it is given."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(()))
        self.seen = []

    def predict(self, left, right, stride):
        self.seen.append(left.shape[:2])
        return Prediction(np.full(left.shape[:2], 5.0, np.float32), np.full(left.shape[:2], 0.25, np.float32))


@pytest.mark.parametrize("options, size", [({"scale": 0.5}, (40, 100)), ({"max_size": 50}, (20, 50)),
                                           ({"max_size": 500}, (80, 200))])
def test_resized_inputs_give_disparity_in_original_pixels(options, size):
    model = ConstantModel()
    left = np.zeros((80, 200, 3), np.uint8)
    pred = Predictor(model, **options)(left, left)
    assert model.seen == [size]
    assert pred.disparity.shape == (80, 200)
    np.testing.assert_allclose(pred.disparity, 5.0 * 200 / size[1], rtol=1e-6)
    np.testing.assert_allclose(pred.occlusion, 0.25, rtol=1e-6)


def test_predictor_refuses_pairs_of_two_sizes_even_when_resizing():
    left, right = np.zeros((40, 64, 3), np.uint8), np.zeros((48, 80, 3), np.uint8)
    for options in ({}, {"scale": 0.5}, {"max_size": 32}):
        with pytest.raises(ValueError, match="left image is 64x40 but right image is 80x48"):
            Predictor(ConstantModel(), **options)(left, right)


@pytest.mark.parametrize("height, tile, overlap, align", [(100, 32, 8, 1), (97, 33, 9, 3), (540, 128, 32, 2),
                                                      (65, 64, 0, 4), (50, 64, 16, 3), (64, 64, 16, 1)])
def test_row_bands_cover_the_image_with_aligned_overlapping_bands(height, tile, overlap, align):
    bands = row_bands(height, tile, overlap, align)
    assert bands[0][0] == 0 and bands[-1][1] == height
    if tile >= height:
        assert bands == [(0, height)]
    for start, stop in bands:
        assert start % align == 0 and (tile <= stop - start < tile + align or tile >= height)
    for (start, stop), (next_start, _) in zip(bands, bands[1:]):
        assert start < next_start and stop - next_start >= overlap
    weights = band_weights(bands)
    total = np.zeros(height)
    for (start, stop), weight in zip(bands, weights):
        assert weight.shape == (stop - start,) and (weight > 0).all() and (weight <= 1).all()
        total[start:stop] += weight
    shared = np.zeros(height, bool)
    for (_, stop), (next_start, _) in zip(bands, bands[1:]):
        shared[next_start:stop] = True
    assert (total[~shared] == 1).all() and (total > 0).all()


@pytest.mark.parametrize("tile, overlap, align, message", [(8, 2, 1, "at least 16 rows"), (32, 32, 1, "overlap in"),
                                                           (32, -1, 1, "overlap in"), (32, 30, 3, "at least the stride 3")])
def test_row_bands_refuse_tilings_that_cannot_work(tile, overlap, align, message):
    with pytest.raises(ValueError, match=message):
        row_bands(100, tile, overlap, align)
    with pytest.raises(ValueError, match=message):
        Predictor(ConstantModel(), stride=align, tile=tile, tile_overlap=overlap)


@pytest.mark.parametrize("stride", [7, 0, 2.0, True, "2"])
def test_predictor_refuses_a_stride_before_any_image(stride):
    with pytest.raises(ValueError, match="stride must be one of"):
        Predictor(ConstantModel(), stride=stride)


class BandModel(ConstantModel):
    """Predicts, for its k-th call, disparity k and occlusion k / 10 everywhere; records the
    rows it was told it sees, and the rows of the left image it was given."""

    def predict(self, left, right, stride, image_rows=None):
        self.seen.append((image_rows, int(left[0, 0, 0]), left.shape[0]))
        k = float(len(self.seen) - 1)
        return Prediction(np.full(left.shape[:2], k, np.float32), np.full(left.shape[:2], k / 10, np.float32))


def test_tiled_prediction_runs_each_band_and_fades_between_them():
    model = BandModel()
    left = np.repeat(np.arange(90, dtype=np.uint8)[:, None, None], 20, axis=1).repeat(3, axis=2)  # pixel = its row
    pred = Predictor(model, stride=2, tile=32, tile_overlap=8)(left, left)
    bands = row_bands(90, 32, 8, 2)
    assert len(bands) > 2
    assert model.seen == [((start, 90), start, stop - start) for start, stop in bands]
    for k, (start, stop) in enumerate(bands):
        below = bands[k + 1][0] if k + 1 < len(bands) else stop
        above = bands[k - 1][1] if k > 0 else start
        np.testing.assert_array_equal(pred.disparity[above:below], k)  # rows of this band alone
        if k + 1 < len(bands):  # rows shared with the next band move from k to k + 1, row by row
            fade = pred.disparity[below:stop, 0]
            assert (fade > k).all() and (fade < k + 1).all() and (np.diff(fade) > 0).all()
    np.testing.assert_allclose(pred.occlusion, pred.disparity / 10, rtol=1e-6)


class PixelModel(ConstantModel):
    """Each output pixel depends on its own input pixel only: tiling must not change anything."""

    def predict(self, left, right, stride, image_rows=None):
        disparity = left[..., 0].astype(np.float32) * 0.5 + right[..., 1]
        return Prediction(disparity, disparity / 1000)


@pytest.mark.parametrize("options", [{}, {"scale": 0.5}, {"max_size": 64}])
def test_tiling_a_pixelwise_model_changes_nothing(rng, options):
    left, right = (np.asarray(torch.randint(0, 256, (101, 77, 3), generator=rng), np.uint8) for _ in range(2))
    whole = Predictor(PixelModel(), **options)(left, right)
    for tile, overlap in ((16, 4), (24, None), (40, 0), (200, None)):
        tiled = Predictor(PixelModel(), **options, tile=tile, tile_overlap=overlap)(left, right)
        np.testing.assert_allclose(tiled.disparity, whole.disparity, rtol=1e-6)
        np.testing.assert_allclose(tiled.occlusion, whole.occlusion, rtol=1e-6)


def test_tiled_aauformer_prediction(checkpoint):
    model = aauformer.load_checkpoint(checkpoint).eval()
    p = pair(3, SyntheticConfig(height=60, width=40, min_disparity=1.0, max_disparity=6.0, layers=1))
    left, right = p["left"], p["right"]
    whole = Predictor(model, stride=3)(left, right)
    one_band = Predictor(model, stride=3, tile=60)(left, right)
    np.testing.assert_array_equal(one_band.disparity, whole.disparity)
    tiled = Predictor(model, stride=3, tile=24, tile_overlap=6)(left, right)
    assert tiled.disparity.shape == (60, left.shape[1])
    assert np.isfinite(tiled.disparity).all() and (tiled.disparity >= 0).all()
    assert ((tiled.occlusion >= 0) & (tiled.occlusion <= 1)).all()
    assert not np.allclose(tiled.disparity, whole.disparity)


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_autocast_weights_give_the_same_outputs_without_the_casts(rng, backend):
    """The copy with half-precision convolution and linear weights (weight norm baked) gives,
    under bf16 autocast, exactly the original's outputs; the norms and tables stay float32 and
    the original model is untouched."""
    torch.manual_seed(0)
    model = aauformer.build_model("base", backend=backend).eval()
    for p in model.parameters():  # non-trivial values everywhere (zero-initialised biases too)
        p.data.add_(torch.randn_like(p) * 0.02)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    copy = autocast_weights(model, torch.bfloat16)
    left, right = (torch.rand(1, 3, 40, 64, generator=rng) for _ in range(2))
    casts = {}
    for name, net in (("model", model), ("copy", copy)):
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16), ParameterCasts() as counter:
            casts[name], outputs = counter, net(left, right, 2)
        if name == "model":
            expected = outputs
    for key in ("disp", "occ", "disp_low", "log_plan"):
        assert torch.equal(outputs[key], expected[key]), key
    assert casts["model"].count > 100 and casts["copy"].count == 0, (casts["model"].count, casts["copy"].count)
    for name, module in copy.named_modules():
        if isinstance(module, (torch.nn.Conv2d, torch.nn.Linear, PatchEmbed)):
            assert module.weight.dtype == torch.bfloat16, name
            assert module.bias is None or module.bias.dtype == torch.bfloat16, name
    dtypes = {name: p.dtype for name, p in copy.named_parameters()}
    assert dtypes["encoder.0.cross.norm.weight"] == dtypes["head.phi"] == torch.float32
    assert not any("parametrizations" in name for name in dtypes)
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_autocast_weights_refuses_what_it_cannot_keep_exact():
    from torch.nn.utils.parametrizations import weight_norm

    linear = torch.nn.Sequential(weight_norm(torch.nn.Linear(4, 4)))
    with pytest.raises(ValueError, match="parametrised Conv2d weights only, '0' is a Linear"):
        autocast_weights(linear, torch.bfloat16)
    hooked = torch.nn.Sequential(torch.nn.Conv2d(3, 3, 1))
    hooked[0].register_forward_hook(lambda module, args, output: output * 2)
    with pytest.raises(ValueError, match="no module hooks, '0' has some"):
        autocast_weights(hooked, torch.bfloat16)


class ParameterCasts(TorchDispatchMode):
    """Counts the copies made of parameters (autocast's weight casts)."""

    def __enter__(self):
        self.count = 0
        return super().__enter__()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._to_copy.default and isinstance(args[0], torch.nn.Parameter):
            self.count += 1
        return func(*args, **(kwargs or {}))


def test_half_precision_on_the_cpu_warns():
    with pytest.warns(UserWarning, match="far slower than fp32"):
        Predictor(ConstantModel(), precision="bf16")


def test_evaluate_synthetic_states_masks_and_writes_json(tmp_path, checkpoint, capsys):
    out = tmp_path / "eval.json"
    code = main(["evaluate", "--dataset", "synthetic", "--synthetic_size", "32x64", "--synthetic_disparity", "1,8",
                 "--synthetic_length", "2", "--checkpoint", checkpoint, "--stride", "4", "--device", "cpu",
                 "--json", str(out)])
    assert code == 0
    table = capsys.readouterr().out
    assert "all: every pixel (exact GT)" in table and "noc: all, minus the exact occlusion mask" in table
    assert "occlusion IoU" in table and "EPE px" in table
    result = json.loads(out.read_text())
    assert result["images"] == 2 and result["trained"] is True
    assert result["backend"] == ("cpp" if "cpp" in ak.available_backends() else "torch")  # what auto chose
    epes = [image["all"]["epe"] for image in result["per_image"]]
    assert result["results"]["all"]["mean"]["epe"] == pytest.approx(np.mean(epes))
    assert result["results"]["noc"]["pooled"]["pixels"] < result["results"]["all"]["pooled"]["pixels"]
    assert main(["evaluate", "--dataset", "synthetic", "--json", str(out)]) == 2
    assert f"{out} exists; pass --overwrite" in capsys.readouterr().err


def test_evaluate_records_the_tiling(tmp_path, checkpoint, capsys):
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--dataset", "synthetic", "--synthetic_size", "40x48", "--synthetic_length", "1",
                 "--checkpoint", checkpoint, "--stride", "4", "--device", "cpu", "--tile", "24", "--json", str(out)]) == 0
    assert "24-row bands overlapping by 6" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert (result["tile"], result["tile_overlap"], result["scale"]) == (24, 6, None)
    assert main(["evaluate", "--dataset", "synthetic", "--tile_overlap", "4"]) == 2
    assert "tile_overlap needs tile" in capsys.readouterr().err


def test_evaluate_limit_must_be_positive(capsys):
    assert main(["evaluate", "--dataset", "synthetic", "--synthetic_size", "32x64", "--limit", "0"]) == 2
    assert "--limit must be at least 1" in capsys.readouterr().err


def test_evaluate_refuses_what_it_could_not_score_before_scoring(tmp_path, capsys):
    """No ground truth, an empty GT range, a split the data set does not have, or a --json it
    could not write: each an error before the first pair is scored (the JSON after a long run
    would be lost)."""
    for i in range(2):
        p = pair(i)
        write_png(tmp_path / "K" / "testing" / "image_2" / f"00000{i}_10.png", p["left"])
        write_png(tmp_path / "K" / "testing" / "image_3" / f"00000{i}_10.png", p["right"])
    sgbm = ["--method", "sgbm", "--sgbm_disparities", "16"]
    assert main(["evaluate", "--dataset", "kitti15", "--data_root", str(tmp_path / "K"), "--split", "testing",
                 *sgbm]) == 2
    assert "split testing of kitti15: none of its 2 pairs has a ground-truth disparity file" in capsys.readouterr().err
    synthetic = ["evaluate", "--dataset", "synthetic", "--synthetic_size", "32x64", "--synthetic_length", "1", *sgbm]
    for value in ("0", "-5"):
        assert main([*synthetic, "--max_disp", value]) == 2
        assert f"error: --max_disp must be > 0, got {value}" in capsys.readouterr().err
    assert main([*synthetic, "--split", "bogus"]) == 2
    assert "the synthetic data set has no splits (got split 'bogus')" in capsys.readouterr().err
    assert main(["evaluate", "--dataset", "motorcycle", "--split", "bogus", *sgbm]) == 2
    assert "the motorcycle pair has no splits" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    for target, message in ((tmp_path, "is a folder; give a file name"),
                            (tmp_path / "file" / "r.json", f"{tmp_path / 'file'} is a file")):
        assert main([*synthetic, "--json", str(target), "--overwrite"]) == 2
        captured = capsys.readouterr()
        assert message in captured.err and not captured.out  # refused before any table


def test_every_data_set_states_what_its_masks_score():
    for name in ("synthetic", "motorcycle", *aauformer.data.DATASETS):
        masks = evaluate.mask_descriptions(name, None)
        assert masks["all"] and all(masks.values()), name


def test_command_module_goes_through_the_error_boundary():
    """``python -m aauformer.evaluate`` in a fresh interpreter: bad input is one line and exit code 2."""
    run = subprocess.run([sys.executable, "-m", "aauformer.evaluate", "--dataset", "synthetic", "--limit", "0"],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().splitlines() == ["error: --limit must be at least 1, got 0"]


def test_predict_without_depth_outputs_needs_no_calibration_file_and_keeps_earlier_outputs(tmp_path, checkpoint,
                                                                                            capsys):
    scenes(tmp_path / "data", ["Piano"], calib=False)
    out = tmp_path / "out"
    args = ["predict", "-l", str(tmp_path / "data" / "Piano" / "im0.png"), "-r", str(tmp_path / "data" / "Piano" / "im1.png"),
            "-o", str(out), "--checkpoint", checkpoint, "--stride", "4", "--device", "cpu", "--calib", "auto",
            "--save", "png", "npy"]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == ["Piano.npy", "Piano_disp.png"]
    (out / "Piano.npy").write_bytes(b"an earlier result")
    assert main(args) == 2
    assert "2 output files exist in" in capsys.readouterr().err
    assert (out / "Piano.npy").read_bytes() == b"an earlier result"
    assert main([*args, "--overwrite"]) == 0
    assert np.load(out / "Piano.npy").shape == (24, 40)


def test_predict_refuses_a_calibration_of_another_resolution(tmp_path, checkpoint, capsys):
    scenes(tmp_path / "data", ["Piano"], calib=False)
    (tmp_path / "data" / "Piano" / "calib.txt").write_text(MIDDLEBURY_CALIB + "width=80\nheight=48\n")  # images: 40x24
    code = main(["predict", "-l", str(tmp_path / "data" / "Piano" / "im0.png"), "-r", str(tmp_path / "data" / "Piano" / "im1.png"),
                 "-o", str(tmp_path / "out"), "--checkpoint", checkpoint, "--stride", "4", "--device", "cpu",
                 "--calib", "auto"])
    assert code == 1
    assert "is for 80x48 images, the image is 40x24" in capsys.readouterr().err


def test_evaluate_time_leaves_out_the_warm_up(monkeypatch, checkpoint):
    class SlowFirstCall(ConstantModel):
        tile = tile_overlap = None

        def __call__(self, left, right):
            if not self.seen:
                time.sleep(1.0)  # e.g. Triton compiling its kernels
            return self.predict(left, right, None)

    monkeypatch.setattr(evaluate, "predictor_from_args", lambda model, args: SlowFirstCall())
    result = evaluate.evaluate(evaluate_args("--dataset", "synthetic", "--synthetic_size", "32x64",
                                             "--synthetic_length", "2", "--checkpoint", checkpoint, "--device", "cpu"))
    assert result["seconds_per_image"] < 0.5


def test_evaluate_sgbm_on_the_motorcycle(tmp_path, capsys):
    pytest.importorskip("skimage")
    out = tmp_path / "sgbm.json"
    assert main(["evaluate", "--dataset", "motorcycle", "--method", "sgbm", "--sgbm_disparities", "64",
                 "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "finite GT (inf = none)" in table and "row-filled" in table
    result = json.loads(out.read_text())
    assert result["sgbm"]["P1"] == 216 and result["sgbm"]["num_disparities"] == 64
    # the reference measurement (stereo-ecosystem.md §5)
    assert result["results"]["all"]["mean"]["epe"] == pytest.approx(1.54, abs=0.1)


def test_evaluate_states_the_split_it_scored(tmp_path, capsys):
    p = pair(7)
    write_png(tmp_path / "frames_cleanpass" / "TEST" / "A" / "0000" / "left" / "0006.png", p["left"])
    write_png(tmp_path / "frames_cleanpass" / "TEST" / "A" / "0000" / "right" / "0006.png", p["right"])
    write_pfm(tmp_path / "disparity" / "TEST" / "A" / "0000" / "left" / "0006.pfm", p["disp_left"])
    out = tmp_path / "things.json"
    assert main(["evaluate", "--dataset", "things", "--data_root", str(tmp_path), "--method", "sgbm",
                 "--sgbm_disparities", "16", "--json", str(out)]) == 0
    assert capsys.readouterr().out.startswith("things TEST (1 images)")
    result = json.loads(out.read_text())
    assert (result["split"], result["data_root"]) == ("TEST", str(tmp_path))


def test_evaluate_sgbm_on_images_narrower_than_its_range(capsys):
    assert main(["evaluate", "--dataset", "synthetic", "--synthetic_size", "32x64", "--synthetic_length", "1",
                 "--method", "sgbm", "--sgbm_disparities", "64"]) == 2
    assert "SGBM needs images wider than min_disparity + num_disparities = 64 px, got 64 px" in capsys.readouterr().err


def test_demo_errors_are_one_line(tmp_path, capsys):
    assert main(["demo", "-o", str(tmp_path), "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert f"error: checkpoint {tmp_path / 'none.safetensors'} does not exist" in capsys.readouterr().err


def test_demo_outputs(tmp_path, checkpoint, capsys):
    pytest.importorskip("skimage")
    pytest.importorskip("matplotlib")
    from aauformer.demo import check_output_dir, run_demo

    summary = run_demo(str(tmp_path), checkpoint, stride=4, device="cpu", backend="torch")
    printed = capsys.readouterr().out
    assert summary["trained"] and "UNTRAINED" not in printed
    assert "OpenCV SGBM, holes row-filled" in printed and "numDisparities 64" in printed
    for name in ("comparison.png", "results.json", "motorcycle_left_disp.png", "motorcycle_left.ply",
                 "motorcycle_left_depth.npy", "sgbm_disp.png"):
        assert (tmp_path / name).is_file(), name
    assert io.read_image(tmp_path / "comparison.png").shape[2] == 3
    assert summary["outputs"] == sorted(p.name for p in tmp_path.iterdir())  # results.json included
    assert summary["results"]["sgbm_row_filled"]["epe"] == pytest.approx(1.54, abs=0.1)
    depth = np.load(tmp_path / "motorcycle_left_depth.npy")
    disp = np.load(tmp_path / "motorcycle_left.npy")
    ok = disp > 0
    np.testing.assert_allclose(depth[ok], 0.193001 * 994.978 / (disp[ok] + 31.086), rtol=1e-5)
    check_output_dir(tmp_path, "motorcycle_left")  # a rerun may replace every file the demo wrote
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"holds files the demo does not write \(notes.txt\)"):
        check_output_dir(tmp_path, "motorcycle_left")


def test_module_entry_point(tmp_path, checkpoint):
    """``python -m aauformer predict`` in a fresh interpreter, on folders of left and right images."""
    for i in range(2):
        p = pair(80 + i)
        write_png(tmp_path / "left" / f"frame{i}.png", p["left"])
        write_png(tmp_path / "right" / f"frame{i}.png", p["right"])
    run = subprocess.run([sys.executable, "-m", "aauformer", "predict", "-l", str(tmp_path / "left"), "-r",
                          str(tmp_path / "right"), "-o", str(tmp_path / "o"), "--checkpoint", checkpoint,
                          "--stride", "4", "--device", "cpu", "--save", "npy"],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["frame0.npy", "frame1.npy"]


def test_cuda_graph_needs_a_cuda_model_and_no_tiling():
    with pytest.raises(ValueError, match="need a model on a CUDA device"):
        Predictor(ConstantModel(), cuda_graph=True)
    with pytest.raises(ValueError, match="do not combine"):
        Predictor(ConstantModel(), cuda_graph=True, tile=64)
