"""Training: optimizer settings, exact resume, logs, and DDP equivalence on CPU (gloo)."""
import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import aauformer
from aauformer import evaluate, train as tr
from aauformer.checkpoint import read_checkpoint
from aauformer.cli import main as cli_main
from aauformer.runlog import read_csv_log, read_events
from tests.stereo_files import pair, write_pfm, write_png
from tests.test_cli import evaluate_args

TINY_MODEL = {"embed_dim": 16, "num_heads": (1, 2, 4, 8), "cal_blocks": 2}
ROOT = Path(__file__).resolve().parent.parent


def tiny(out, **overrides) -> tr.TrainConfig:
    values = dict(out=str(out), model_overrides=TINY_MODEL, synthetic_size=(32, 64), synthetic_disparity=(1.0, 8.0),
                  stride=4, batch_size=2, workers=0, progress=False, steps=4, save_every=2, seed=0)
    return tr.TrainConfig(**{**values, **overrides})


def cli_args(cfg: tr.TrainConfig) -> list[str]:
    """The command line that gives ``cfg``."""
    m = cfg.model_overrides
    return ["--out", cfg.out, "--set", f"embed_dim={m['embed_dim']}", "--set",
            f"num_heads={','.join(map(str, m['num_heads']))}", "--set", f"cal_blocks={m['cal_blocks']}",
            "--synthetic_size", "x".join(map(str, cfg.synthetic_size)),
            "--synthetic_disparity", ",".join(map(str, cfg.synthetic_disparity)), "--stride", str(cfg.stride),
            "--batch_size", str(cfg.batch_size), "--workers", "0", "--no_progress", "--steps", str(cfg.steps),
            "--save_every", str(cfg.save_every), "--seed", str(cfg.seed), "--val_every", str(cfg.val_every),
            "--val_limit", str(cfg.val_limit)]


def test_param_groups_follow_the_paper():
    model = tr.build_model("base", **TINY_MODEL)
    groups = tr._param_groups(model, tr.TrainConfig())
    names = [n for g in groups for n in g["names"]]
    assert sorted(names) == sorted(n for n, _ in model.named_parameters())  # every parameter exactly once
    body, head = groups
    assert body["lr"] == 1e-4 and head["lr"] == 2e-4
    assert all(n.startswith("head.") for n in head["names"]) and "head.phi" in head["names"]
    assert not any(n.startswith("head.") for n in body["names"])
    optimizer = torch.optim.AdamW(groups, lr=1e-4, weight_decay=tr.TrainConfig().weight_decay)
    assert all(g["weight_decay"] == 1e-4 for g in optimizer.param_groups)


def test_stream_sampler_splits_the_global_batch_over_ranks():
    one = list(tr.StreamBatchSampler(5, 3, 4, 0, 1, 0, 4))
    two = [list(tr.StreamBatchSampler(5, 3, 4, r, 2, 0, 4)) for r in range(2)]
    assert [a + b for a, b in zip(*two)] == one
    positions = [pos for batch in one for _, (_, pos) in batch]
    assert positions == list(range(16))
    epoch0 = [index for batch in one for index, _ in batch][:5]
    assert sorted(epoch0) == list(range(5))  # an epoch visits every sample once
    assert list(tr.StreamBatchSampler(5, 3, 4, 0, 1, 2, 4)) == one[2:]  # a resumed stream continues it


def test_resume_reproduces_the_loss_sequence(tmp_path):
    first = tr.train(tiny(tmp_path / "a"))
    ckpts = tmp_path / "a" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == [
        "step_0000002.safetensors", "step_0000002.state.safetensors",
        "step_0000004.safetensors", "step_0000004.state.safetensors"]
    assert len(first["losses"]) == 4 and len(set(first["losses"])) == 4

    # Resume a copy from step 2 through the command line: the run's settings come from the checkpoint.
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    for p in (tmp_path / "b" / "checkpoints").glob("step_0000004*"):
        p.unlink()
    assert cli_main(["train", "--resume", str(tmp_path / "b")]) == 0
    log_a, log_b = read_csv_log(tmp_path / "a" / "log.csv"), read_csv_log(tmp_path / "b" / "log.csv")
    assert [r["step"] for r in log_b] == [1, 2, 3, 4]  # rows after the resumed step were dropped, then rewritten
    for a, b in zip(log_a, log_b):
        assert all(a[k] == b[k] for k in tr.LOSS_TERMS + ("grad_norm",)), (a, b)
    final_a = load_file(str(ckpts / "step_0000004.safetensors"))
    final_b = load_file(str(tmp_path / "b" / "checkpoints" / "step_0000004.safetensors"))
    assert all(torch.equal(final_a[k], final_b[k]) for k in final_a)
    state_a = load_file(str(ckpts / "step_0000004.state.safetensors"))
    state_b = load_file(str(tmp_path / "b" / "checkpoints" / "step_0000004.state.safetensors"))
    assert state_a.keys() == state_b.keys() and all(torch.equal(state_a[k], state_b[k]) for k in state_a)

    # The TensorBoard events hold the same numbers as the CSV, once per step after the resume too.
    [events] = list((tmp_path / "a").glob("events.out.tfevents.*"))
    for run, log in ((events, log_a), (tmp_path / "b", log_b)):
        scalars = read_events(run)
        assert [s for s, _ in scalars] == [1, 2, 3, 4]
        np.testing.assert_allclose([v["loss/total"] for _, v in scalars], [r["total"] for r in log], rtol=1e-6)

    with pytest.raises(FileExistsError, match="already holds checkpoints"):
        tr.train(tiny(tmp_path / "a"))
    with pytest.raises(ValueError, match="pass --steps larger"):
        tr.train(tiny(tmp_path / "a", resume=str(tmp_path / "a")))


def test_command_line_errors_are_one_line(tmp_path, capsys):
    assert cli_main(["train", "--dataset", "kitti15", "--data_root", str(tmp_path / "none"),
                     "--out", str(tmp_path)]) == 2
    assert f"error: data root {tmp_path / 'none'} does not exist" in capsys.readouterr().err
    assert cli_main(["train", "--resume", str(tmp_path)]) == 2
    assert f"error: no checkpoint to resume in {tmp_path / 'checkpoints'}" in capsys.readouterr().err
    assert cli_main(["train", "--device", "gpu", "--out", str(tmp_path)]) == 2
    assert "error: unknown device 'gpu'" in capsys.readouterr().err
    assert cli_main(["train", "--crop", "16x8", "--out", str(tmp_path / "run")]) == 2  # before the run folder
    assert "error: crop must be at least 16x16, got 16x8" in capsys.readouterr().err
    assert cli_main(["train", "--cuda_graph", "--device", "cpu", "--out", str(tmp_path / "run")]) == 2
    assert "error: --cuda_graph runs on one CUDA device in one process, this run has device cpu" in capsys.readouterr().err
    for override, message in (("embed_dim=abc", "embed_dim must be an integer, got 'abc'"),
                              ("num_heads=3", "num_heads must be a sequence of integers, got 3")):
        assert cli_main(["train", "--set", override, "--device", "cpu", "--out", str(tmp_path / "run")]) == 2
        assert f"error: {message}" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    (tmp_path / "file").write_text("")
    assert cli_main(["train", "--out", str(tmp_path / "file")]) == 2
    assert f"error: run folder {tmp_path / 'file'} is an existing file" in capsys.readouterr().err


def test_event_files_open_in_tensorboard(tmp_path):
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    from aauformer.runlog import EventWriter

    writer = EventWriter(tmp_path)
    for step in (1, 2, 3):
        writer.scalars(step, {"loss/total": 1.0 / step})
    writer.close()
    acc = event_accumulator.EventAccumulator(str(tmp_path))
    acc.Reload()
    assert [(e.step, round(e.value, 6)) for e in acc.Scalars("loss/total")] == [(1, 1.0), (2, 0.5), (3, 0.333333)]
    resumed = EventWriter(tmp_path, start_step=2)  # a run resumed after step 1 logs steps 2.. again
    resumed.scalars(2, {"loss/total": 4.0})
    resumed.close()
    acc = event_accumulator.EventAccumulator(str(tmp_path))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("loss/total")] == [(1, 1.0), (2, 4.0)]


def test_bf16_autocast_step_on_cpu(tmp_path):
    result = tr.train(tiny(tmp_path, steps=1, precision="bf16", batch_size=1))
    assert np.isfinite(result["losses"][0])


def test_two_process_ddp_matches_one_process(tmp_path):
    """torchrun with 2 gloo processes × 1 sample = 1 process × 2 samples: same losses, weights
    and validation (the two processes score alternate pairs)."""
    single = tiny(tmp_path / "one", steps=3, save_every=3, val_every=3, val_limit=3)
    tr.train(single)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    ddp = dataclasses.replace(single, out=str(tmp_path / "two"))
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                    "-m", "aauformer.train", *cli_args(ddp)], check=True, env=env, cwd=ROOT, timeout=300)
    log_one, log_two = read_csv_log(tmp_path / "one" / "log.csv"), read_csv_log(tmp_path / "two" / "log.csv")
    np.testing.assert_allclose([r["total"] for r in log_two], [r["total"] for r in log_one], rtol=1e-5)
    one = load_file(str(tmp_path / "one" / "checkpoints" / "step_0000003.safetensors"))
    two = load_file(str(tmp_path / "two" / "checkpoints" / "step_0000003.safetensors"))
    with torch.random.fork_rng():
        torch.manual_seed(single.seed)  # the initialisation both runs started from
        initial = tr.build_model("base", **TINY_MODEL).state_dict()
    moved = max((one[k] - initial[k]).abs().max().item() for k in one)
    differ = max((one[k] - two[k]).abs().max().item() for k in one)
    assert moved > 1e-4  # three AdamW steps at lr 1e-4 move the weights ...
    assert differ < 2e-5, differ  # ... and both runs move them alike
    [val_one], [val_two] = read_csv_log(tmp_path / "one" / "val.csv"), read_csv_log(tmp_path / "two" / "val.csv")
    for key in ("epe_all", "bad1_all", "epe_noc", "occ_iou"):
        assert val_two[key] == pytest.approx(val_one[key], rel=1e-3), key


def test_resume_applies_the_given_learning_rates_and_weight_decay(tmp_path):
    tr.train(tiny(tmp_path, steps=2))
    args = ["--resume", str(tmp_path), "--steps", "3", "--lr", "5e-5", "--head_lr", "1e-5", "--weight_decay", "0.5"]
    assert cli_main(["train", *args]) == 0
    row = read_csv_log(tmp_path / "log.csv")[-1]
    assert row["step"] == 3 and row["lr"] == 5e-5 and row["head_lr"] == 1e-5
    cfg = tr.saved_train_config(str(tmp_path))
    assert (cfg["lr"], cfg["head_lr"], cfg["weight_decay"]) == (5e-5, 1e-5, 0.5)
    with safe_open(str(tmp_path / "checkpoints" / "step_0000003.state.safetensors"), framework="pt") as f:
        groups = json.loads(f.metadata()["param_groups"])
    assert [(g["lr"], g["weight_decay"]) for g in groups] == [(5e-5, 0.5), (1e-5, 0.5)]


def test_resuming_an_older_checkpoint_does_not_mix_histories(tmp_path):
    tr.train(tiny(tmp_path / "a"))  # checkpoints at steps 2 and 4
    older = tmp_path / "a" / "checkpoints" / "step_0000002.safetensors"
    with pytest.raises(FileExistsError, match="after step 2 .*step_0000004.safetensors.*--out"):
        tr.train(tiny(tmp_path / "a", resume=str(older), steps=3, keep_checkpoints=1))
    assert sorted(p.name for p in (tmp_path / "a" / "checkpoints").glob("step_*[0-9].safetensors")) == [
        "step_0000002.safetensors", "step_0000004.safetensors"]
    branch = tr.train(tiny(tmp_path / "b", resume=str(older), steps=3, keep_checkpoints=1))
    assert branch["checkpoint"] == tmp_path / "b" / "checkpoints" / "step_0000003.safetensors"
    assert branch["checkpoint"].is_file()


def test_resume_refuses_what_is_not_this_run(tmp_path, capsys):
    """A file that is no run's checkpoint, a corrupt training state, --init_checkpoint beside
    --resume, and a --out holding another run: each one error line, nothing written."""
    run_a = tr.train(tiny(tmp_path / "a", steps=2))["checkpoint"]
    tr.train(tiny(tmp_path / "c", steps=2, seed=1))
    log_c = (tmp_path / "c" / "log.csv").read_text()
    for _ in range(2):  # with its checkpoints, then with its log alone
        assert cli_main(["train", "--resume", str(tmp_path / "a"), "--out", str(tmp_path / "c"), "--steps", "4"]) == 2
        assert "holds another run than the one resumed from" in capsys.readouterr().err
        assert (tmp_path / "c" / "log.csv").read_text() == log_c
        shutil.rmtree(tmp_path / "c" / "checkpoints", ignore_errors=True)
    # A branch stopped before its first checkpoint runs again in its folder.
    tr.train(tiny(tmp_path / "b", resume=str(tmp_path / "a"), steps=3))
    shutil.rmtree(tmp_path / "b" / "checkpoints")
    assert tr.train(tiny(tmp_path / "b", resume=str(tmp_path / "a"), steps=3))["checkpoint"].is_file()
    assert cli_main(["train", "--resume", str(tmp_path / "a"), "--init_checkpoint", str(run_a), "--steps", "4"]) == 2
    assert "error: --init_checkpoint with --resume" in capsys.readouterr().err
    (tmp_path / "image.png").write_bytes(b"\x89PNG")
    for path in (tmp_path / "image.png", tr._state_path(run_a)):
        assert cli_main(["train", "--resume", str(path), "--steps", "4"]) == 2
        assert f"error: {path} is not a checkpoint to resume" in capsys.readouterr().err
    state = tr._state_path(run_a)
    saved = state.read_bytes()
    state.write_bytes(saved[:1000])
    assert cli_main(["train", "--resume", str(tmp_path / "a"), "--steps", "4"]) == 2
    assert f"error: {state} is not a readable training state" in capsys.readouterr().err
    save_file({"x": torch.zeros(1)}, state)
    assert cli_main(["train", "--resume", str(tmp_path / "a"), "--steps", "4"]) == 2
    assert f"error: {state} is not a training state written by aauformer train (missing step" in capsys.readouterr().err
    state.write_bytes(saved)
    assert sorted(p.name for p in (tmp_path / "a" / "checkpoints").iterdir()) == [
        "step_0000002.safetensors", "step_0000002.state.safetensors"]


def test_cuda_graph_train_step_needs_cuda_parameters():
    with pytest.raises(ValueError, match=r"parameters on one CUDA device, got \['cpu'\]"):
        aauformer.CudaGraphTrainStep(lambda batch: None, torch.nn.Linear(2, 2).parameters())


def test_a_batch_of_mixed_image_sizes_asks_for_a_crop():
    def sample(h, w):
        return {"left": torch.zeros(3, h, w), "right": torch.zeros(3, h, w), "disp": torch.zeros(h, w)}

    assert tr._collate([sample(32, 48), sample(32, 48)])["left"].shape == (2, 3, 32, 48)
    with pytest.raises(ValueError, match=r"mixes image sizes \(32x48, 36x52\): pass --crop HxW"):
        tr._collate([sample(32, 48), sample(36, 52)])


def test_init_checkpoint_takes_settings_that_keep_the_weights(tmp_path, capsys):
    first = tr.train(tiny(tmp_path / "a", steps=2))
    tuned = tr.train(tiny(tmp_path / "b", steps=1, save_every=1, init_checkpoint=str(first["checkpoint"]),
                          model_overrides={**TINY_MODEL, "sinkhorn_iters": 3}))
    assert read_checkpoint(tuned["checkpoint"])[0].sinkhorn_iters == 3
    with pytest.raises(ValueError, match="change the model's weights"):
        tr.train(tiny(tmp_path / "c", steps=1, init_checkpoint=str(first["checkpoint"]),
                      model_overrides={**TINY_MODEL, "embed_dim": 32}))
    assert cli_main(["train", "--init_checkpoint", str(first["checkpoint"]), "--model", "large",
                     "--out", str(tmp_path / "d")]) == 2
    assert "--model with --init_checkpoint" in capsys.readouterr().err


def test_validation_scores_the_checkpoints_like_evaluate_and_keeps_the_best(tmp_path):
    plain = tr.train(tiny(tmp_path / "plain"))
    run = tmp_path / "val"
    validated = tr.train(tiny(run, val_every=2, val_limit=3))
    assert validated["losses"] == plain["losses"]  # validating does not disturb the training stream
    rows = read_csv_log(run / "val.csv")
    assert [r["step"] for r in rows] == [2, 4]
    for row in rows:  # synthetic pairs have exact GT and occlusion: every column is filled
        assert all(np.isfinite(row[k]) for k in tr.VAL_COLUMNS), row
        assert 0 <= row["bad3_all"] <= row["bad1_all"] <= 100 and 0 <= row["occ_iou"] <= 1

    # Each row is what `aauformer evaluate` reports for that step's checkpoint on the same pairs.
    for row in rows:
        ckpt = run / "checkpoints" / f"step_{row['step']:07d}.safetensors"
        result = evaluate.evaluate(evaluate_args(
            "--dataset", "synthetic", "--synthetic_size", "32x64", "--synthetic_disparity", "1.0,8.0",
            "--synthetic_length", "3", "--stride", "4", "--device", "cpu", "--checkpoint", str(ckpt), "--no_progress"))
        for mask in ("all", "noc"):
            mean = result["results"][mask]["mean"]
            assert all(mean[k] == pytest.approx(row[f"{k}_{mask}"], rel=1e-6) for k in tr.VAL_METRICS), (mask, row)

    best_row = min(rows, key=lambda r: r["epe_all"])
    best = run / "checkpoints" / tr.BEST
    with safe_open(str(best), framework="pt") as f:
        assert int(f.metadata()["step"]) == best_row["step"]
    weights = load_file(str(run / "checkpoints" / f"step_{best_row['step']:07d}.safetensors"))
    assert all(torch.equal(t, load_file(str(best))[k]) for k, t in weights.items())

    # A resumed run redoes the validation of the steps it redoes, once.
    shutil.copytree(run, tmp_path / "resumed")
    for p in (tmp_path / "resumed" / "checkpoints").glob("step_0000004*"):
        p.unlink()
    tr.train(tiny(tmp_path / "resumed", resume=str(tmp_path / "resumed"), val_every=2, val_limit=3))
    again = read_csv_log(tmp_path / "resumed" / "val.csv")
    assert [r["step"] for r in again] == [2, 4]
    np.testing.assert_allclose([r["epe_all"] for r in again], [r["epe_all"] for r in rows], rtol=1e-6)
    scalars = dict(read_events(tmp_path / "resumed"))
    assert scalars[4]["val/epe_all"] == pytest.approx(rows[1]["epe_all"], rel=1e-6)


def test_validation_holdout_and_split_choice(tmp_path):
    cfg = tiny(tmp_path, synthetic_length=7, val_every=2, val_holdout=3, crop=(16, 32))
    train_set, val_set = tr._datasets(cfg)
    train_names = {train_set[i]["name"] for i in range(len(train_set))}
    val_names = {val_set[i]["name"] for i in range(len(val_set))}
    assert len(train_names) == 4 and len(val_names) == 3 and not train_names & val_names
    assert train_names | val_names == {f"synthetic_{i:06d}" for i in range(7)}
    assert val_names == {tr._datasets(cfg)[1][i]["name"] for i in range(3)}  # the same pairs every time
    assert train_set[0]["left"].shape[-2:] == (16, 32)
    assert val_set[0]["left"].shape[-2:] == (32, 64)  # validation pairs are not cropped or jittered
    loaded = train_set.base.load(val_set.indices[0])["left"]
    np.testing.assert_array_equal(val_set[0]["left"].permute(1, 2, 0).numpy(), loaded)

    # A data set whose evaluation split is (or overlaps) its training split must hold pairs out.
    folder = tmp_path / "pairs"
    for i in range(3):
        sample = pair(i)
        write_png(folder / "left" / f"{i}.png", sample["left"])
        write_png(folder / "right" / f"{i}.png", sample["right"])
        write_pfm(folder / "disparity" / f"{i}.pfm", sample["disp_left"])
        if i < 2:  # a split without ground truth
            write_png(folder / "nogt" / "left" / f"{i}.png", sample["left"])
            write_png(folder / "nogt" / "right" / f"{i}.png", sample["right"])
    with pytest.raises(ValueError, match="shares 3 of its 3 pairs with the training split: pass --val_holdout N"):
        tr._datasets(tiny(tmp_path, dataset="folder", data_root=str(folder), val_every=2))
    with pytest.raises(ValueError, match="has no ground truth"):
        tr._datasets(tiny(tmp_path, dataset="folder", data_root=str(folder), val_every=2, val_split="nogt"))
    with pytest.raises(ValueError, match="the training split of folder has no ground truth .*--split"):
        tr._datasets(tiny(tmp_path, dataset="folder", data_root=str(folder), split="nogt"))
    kept, held = tr._datasets(tiny(tmp_path, dataset="folder", data_root=str(folder), val_every=2, val_holdout=1))
    assert (len(kept), len(held)) == (2, 1)
    with pytest.raises(ValueError, match="cannot hold out 3 of 3"):
        tr._datasets(tiny(tmp_path, dataset="folder", data_root=str(folder), val_every=2, val_holdout=3))
    with pytest.raises(ValueError, match="need --val_every"):
        tiny(tmp_path, val_holdout=2)
    with pytest.raises(ValueError, match="not both"):
        tiny(tmp_path, val_every=1, val_holdout=2, val_split="val")


def test_learning_rate_decay_follows_the_step_and_survives_a_resume(tmp_path):
    tr.train(tiny(tmp_path / "a", steps=5, save_every=2, lr_decay=0.5, lr_decay_every=2))
    rows = read_csv_log(tmp_path / "a" / "log.csv")
    np.testing.assert_allclose([r["lr"] for r in rows], [1e-4, 1e-4, 5e-5, 5e-5, 2.5e-5], rtol=1e-12)
    np.testing.assert_allclose([r["head_lr"] for r in rows], [2e-4, 2e-4, 1e-4, 1e-4, 5e-5], rtol=1e-12)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    for p in (tmp_path / "b" / "checkpoints").glob("step_000000[45]*"):
        p.unlink()
    tr.train(tiny(tmp_path / "b", resume=str(tmp_path / "b"), steps=5, save_every=2, lr_decay=0.5, lr_decay_every=2))
    again = read_csv_log(tmp_path / "b" / "log.csv")
    assert [r["lr"] for r in again] == [r["lr"] for r in rows]
    assert [r["total"] for r in again] == [r["total"] for r in rows]
    # By default a decay happens once an epoch: 5 samples at batch 2 are 3 steps.
    tr.train(tiny(tmp_path / "c", steps=4, save_every=4, synthetic_length=5, lr_decay=0.9))
    np.testing.assert_allclose([r["lr"] for r in read_csv_log(tmp_path / "c" / "log.csv")],
                               [1e-4, 1e-4, 1e-4, 9e-5], rtol=1e-12)
    with pytest.raises(ValueError, match="lr_decay must be in"):
        tiny(tmp_path, lr_decay=1.5)


def test_warmup_and_cosine_schedule(tmp_path):
    steps, warmup = 9, 3
    expected = [s / warmup for s in range(1, warmup + 1)]
    expected += [0.5 + 0.5 * np.cos(np.pi * k / (steps - warmup)) for k in range(steps - warmup)]
    cfg = tiny(tmp_path / "a", steps=steps, warmup=warmup, lr_schedule="cosine", save_every=steps)
    factors = [tr.lr_factor(cfg, s, 1) for s in range(1, steps + 1)]
    np.testing.assert_allclose(factors, expected, rtol=1e-12)
    assert factors[warmup] == 1 and 0 < factors[-1] < 0.1  # peak right after the warm-up, near 0 at the end
    # warm-up in front of the step decay; the decay keeps counting from step 1
    stepped = tiny(tmp_path, steps=6, warmup=2, lr_decay=0.5, lr_decay_every=2)
    assert [tr.lr_factor(stepped, s, 2) for s in range(1, 7)] == [0.5, 1, 0.5, 0.5, 0.25, 0.25]
    short = dataclasses.replace(cfg, steps=4)  # the logged rates are the factor times each group's base
    tr.train(short)
    rows = read_csv_log(tmp_path / "a" / "log.csv")
    np.testing.assert_allclose([r["lr"] for r in rows], [1e-4 * tr.lr_factor(short, s, 1) for s in range(1, 5)])
    np.testing.assert_allclose([r["head_lr"] for r in rows], [2e-4 * tr.lr_factor(short, s, 1) for s in range(1, 5)])
    with pytest.raises(ValueError, match="belong to --lr_schedule step"):
        tiny(tmp_path, lr_schedule="cosine", lr_decay=0.9)
    with pytest.raises(ValueError, match="warmup must be in"):
        tiny(tmp_path, steps=3, warmup=3)
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        tiny(tmp_path, lr_schedule="linear")


def test_best_checkpoint_survives_a_resume_only_from_its_own_history(tmp_path):
    from aauformer.checkpoint import save_checkpoint

    model = tr.build_model("base", **TINY_MODEL)
    (tmp_path / "val.csv").write_text("step,epe_all\n2,3.5\n4,2.5\n6,3.0\n")
    assert tr._best_epe(tmp_path, 6) == math.inf  # no best checkpoint yet
    save_checkpoint(model, tmp_path / "checkpoints" / tr.BEST, metadata={"step": 4})
    assert tr._best_epe(tmp_path, 6) == 2.5
    assert tr._best_epe(tmp_path, 4) == 2.5
    assert tr._best_epe(tmp_path, 2) == math.inf  # best is from a step being redone: the next validation replaces it


def test_a_run_saved_before_the_view_swap_resumes_without_it(tmp_path, monkeypatch):
    saved = dataclasses.asdict(tiny(tmp_path))
    del saved["view_swap"]
    monkeypatch.setattr(tr, "saved_train_config", lambda resume: dict(saved))
    parser = argparse.ArgumentParser()
    tr.add_arguments(parser)
    assert tr.config_from_args(parser.parse_args(["--resume", str(tmp_path)])).view_swap == 0.0
    assert tr.config_from_args(parser.parse_args(["--resume", str(tmp_path), "--view_swap", "0.3"])).view_swap == 0.3
    assert tr.config_from_args(parser.parse_args([])).view_swap == 0.5
    assert not any(isinstance(t, tr.ViewSwap) for t in tr._dataset(tiny(tmp_path, view_swap=0.0)).transform.transforms)
