"""``aauformer train``: AdamW training with bf16 autocast, checkpoints with exact resume, CSV and
TensorBoard logs, and DistributedDataParallel under ``torchrun``.

    python -m aauformer.train --dataset synthetic --steps 1000 --out runs/synthetic
    torchrun --nproc_per_node 8 -m aauformer.train --dataset things --data_root DATA/SceneFlow ...

Reproducibility: sample ``p`` of the stream (``p = step · batch + i``) is index
``perm_e[p mod n]`` of the data set (``perm_e`` a permutation seeded by ``(seed, e)``,
``e = p // n``) augmented with random numbers seeded by ``(seed, p)``. With ``W`` processes,
rank ``r`` takes samples ``r·B/W … (r+1)·B/W − 1`` of each step; DDP averages the gradients,
and the loss is the mean of per-sample losses, so the update does not depend on ``W`` or on the
number of loader workers, and a resumed run continues the same sequence.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.distributed as dist
from safetensors import safe_open
from safetensors.torch import save_file
from torch.utils.data import DataLoader, Sampler, default_collate

from .checkpoint import load_checkpoint, read_safetensors, save_checkpoint
from .cli import command_main, parse_override, parse_range, parse_size
from .config import STRIDES
from .data import (DATASETS, ColorJitter, Compose, RandomCrop, RightImageJitter, StereoSubset, SyntheticConfig,
                   ViewSwap, build_dataset, holdout_indices, pairs_with_ground_truth)
from .evaluate import DEFAULT_MAX_DISP, mask_descriptions, score_images
from .metrics import image_means
from .graphs import CudaGraphTrainStep
from .imaging import normalize
from .inference import BACKENDS, Predictor, resolve_device
from .loss import AAUformerLoss
from .model import MIN_SIZE, AAUformer, build_model
from .runlog import CSVLog, EventWriter, read_csv_log

LOSS_TERMS = ("total", "rr", "l1_raw", "l1", "occ_bce")
LOG_COLUMNS = ("step", *LOSS_TERMS, "grad_norm", "lr", "head_lr", "samples_per_s", "skipped")
VAL_METRICS = ("epe", "bad1", "bad3", "d1")
VAL_COLUMNS = ("step", *(f"{k}_{mask}" for mask in ("all", "noc") for k in VAL_METRICS), "occ_iou", "seconds")
HEAD_PREFIX = "head."
LR_SCHEDULES = ("step", "cosine")
BEST = "best.safetensors"


@dataclass
class TrainConfig:
    out: Optional[str] = None  # default: the resumed run's folder, else runs/train
    model: str = "base"
    model_overrides: dict = field(default_factory=dict)
    init_checkpoint: Optional[str] = None  # start from these weights (fine-tuning)
    resume: Optional[str] = None  # a run folder or a step_*.safetensors of one
    dataset: str = "synthetic"
    data_root: Optional[str] = None
    split: Optional[str] = None
    crop: Optional[tuple] = None  # (height, width)
    augment: bool = True
    view_swap: float = 0.5  # probability of the mirrored view swap (with augment; where right-view GT exists)
    synthetic_size: tuple = (96, 160)
    synthetic_disparity: tuple = (2.0, 24.0)
    synthetic_length: int = 10000
    steps: int = 1000
    batch_size: Optional[int] = None  # global; default one sample per process
    lr: float = 1e-4  # everything outside the regression head
    head_lr: float = 2e-4  # regression head (Sinkhorn phi, context adjustment layer)
    weight_decay: float = 1e-4
    lr_decay: float = 1.0  # both learning rates times lr_decay every lr_decay_every steps (STTR: 0.99 an epoch)
    lr_decay_every: Optional[int] = None  # default: the steps of one epoch
    lr_schedule: str = "step"  # "step": the lr_decay steps above; "cosine": from the rate to 0 at `steps`
    warmup: int = 0  # linear warm-up of both rates over the first N steps
    clip: float = 0.1  # max gradient norm (STTR's value); 0 disables clipping
    precision: str = "auto"  # bf16 on CUDA, fp32 on CPU
    cuda_graph: bool = False  # replay forward, loss and backward from a CUDA graph (one process, one input size)
    stride: int = 3
    backend: str = "auto"
    device: str = "auto"
    seed: int = 0
    workers: int = 2
    save_every: int = 500
    keep_checkpoints: int = 0  # keep only the newest N checkpoints; 0 keeps all
    log_every: int = 1
    progress: bool = True
    val_every: int = 0  # validate every N steps and at the end; 0: never
    val_holdout: int = 0  # validate on this many training pairs, left out of training
    val_split: Optional[str] = None  # else on this split (default: the data set's evaluation split)
    val_limit: int = 100  # at most this many pairs of val_split, evenly spaced

    def __post_init__(self):
        if self.stride not in STRIDES:
            raise ValueError(f"stride must be one of {STRIDES}, got {self.stride}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be auto, fp32 or bf16, got {self.precision!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.steps < 1 or self.save_every < 1 or self.log_every < 1:
            raise ValueError("steps, save_every and log_every must be >= 1")
        if not 0 <= self.view_swap <= 1:
            raise ValueError(f"view_swap is a probability, got {self.view_swap}")
        if not 0 < self.lr_decay <= 1 or (self.lr_decay_every is not None and self.lr_decay_every < 1):
            raise ValueError("lr_decay must be in (0, 1] and lr_decay_every >= 1")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.lr_schedule == "cosine" and (self.lr_decay != 1 or self.lr_decay_every is not None):
            raise ValueError("--lr_decay/--lr_decay_every belong to --lr_schedule step, not cosine")
        if not 0 <= self.warmup < self.steps:
            raise ValueError(f"warmup must be in [0, steps), got {self.warmup} with steps {self.steps}")
        if self.val_every < 0 or self.val_holdout < 0 or self.val_limit < 1:
            raise ValueError("val_every and val_holdout must be >= 0, val_limit >= 1")
        if (self.val_holdout or self.val_split) and not self.val_every:
            raise ValueError("--val_holdout and --val_split need --val_every N (how often to validate)")
        if self.val_holdout and self.val_split:
            raise ValueError("give --val_holdout or --val_split, not both")
        if self.crop is not None and min(self.crop) < MIN_SIZE:
            raise ValueError(f"crop must be at least {MIN_SIZE}x{MIN_SIZE}, got {self.crop[0]}x{self.crop[1]}")


def lr_factor(cfg: TrainConfig, step: int, decay_every: int) -> float:
    """Both learning rates at ``step`` (1-based) as a fraction of ``lr``/``head_lr``: a linear
    warm-up, then the schedule. A function of the step alone, so a resume needs no scheduler state."""
    if step <= cfg.warmup:
        return step / cfg.warmup
    if cfg.lr_schedule == "cosine":
        progress = (step - cfg.warmup - 1) / (cfg.steps - cfg.warmup)
        return 0.5 * (1 + math.cos(math.pi * progress))
    return cfg.lr_decay ** ((step - 1) // decay_every)


# --- distributed setup -----------------------------------------------------------------------

@dataclass
class _Process:
    rank: int
    world: int
    device: torch.device
    owns_group: bool  # this call initialised the process group (and destroys it)


def _process(device_name: str) -> _Process:
    """Rank, world size and device from the ``torchrun`` environment (single process without)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = resolve_device(device_name)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    owns = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        owns = True
    return _Process(rank, world, device, owns)


class StreamBatchSampler(Sampler):
    """Batches of ``(index, (seed, position))`` for one rank, from ``start_step`` to ``steps``."""

    def __init__(self, size: int, seed: int, batch_size: int, rank: int, world: int, start_step: int, steps: int):
        self.size, self.seed, self.rank = size, seed, rank
        self.local = batch_size // world
        self.batch_size, self.start_step, self.steps = batch_size, start_step, steps
        self._epoch, self._perm = -1, None

    def position_item(self, position: int) -> tuple[int, tuple[int, int]]:
        epoch, offset = divmod(position, self.size)
        if epoch != self._epoch:
            self._epoch, self._perm = epoch, np.random.default_rng([self.seed, epoch]).permutation(self.size)
        return int(self._perm[offset]), (self.seed, position)

    def __iter__(self):
        for step in range(self.start_step, self.steps):
            first = step * self.batch_size + self.rank * self.local
            yield [self.position_item(p) for p in range(first, first + self.local)]

    def __len__(self) -> int:
        return self.steps - self.start_step


# --- checkpoints ------------------------------------------------------------------------------

def _param_groups(model: AAUformer, cfg: TrainConfig) -> list[dict]:
    named = list(model.named_parameters())
    head = [(n, p) for n, p in named if n.startswith(HEAD_PREFIX)]
    body = [(n, p) for n, p in named if not n.startswith(HEAD_PREFIX)]
    return [{"params": [p for _, p in group], "names": [n for n, _ in group], "lr": lr}
            for group, lr in ((body, cfg.lr), (head, cfg.head_lr))]


def _state_path(weights: Path) -> Path:
    return weights.with_name(weights.name.replace(".safetensors", ".state.safetensors"))


def save_training_checkpoint(path: Path, model: AAUformer, optimizer: torch.optim.Optimizer, step: int,
                             cfg: TrainConfig) -> Path:
    """``step_N.safetensors`` (weights + config, loadable by ``load_checkpoint``) and
    ``step_N.state.safetensors`` (AdamW state, RNG states, step). The state is written first,
    so a weights file always has its state next to it."""
    state = optimizer.state_dict()
    tensors = {f"optimizer.{index}.{key}": value.detach().cpu().contiguous()
               for index, entries in state["state"].items() for key, value in entries.items()}
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tensors["rng.cuda"] = torch.cuda.get_rng_state()
    groups = [{k: v for k, v in g.items() if k != "params"} for g in state["param_groups"]]
    meta = {"step": str(step), "param_groups": json.dumps(groups),
            "train_config": json.dumps(dataclasses.asdict(cfg))}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _state_path(path).with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, _state_path(path))
    return save_checkpoint(model, path, overwrite=True, metadata={"step": step})


def _checkpoints(folder: Path) -> list[Path]:
    """The ``step_N.safetensors`` weights in ``folder``, by step."""
    return sorted((p for p in folder.glob("step_*.safetensors") if ".state." not in p.name), key=_step_of)


def _step_of(weights: Path) -> int:
    return int(weights.name[len("step_"):].split(".")[0])


def _find_checkpoint(resume: str) -> Path:
    path = Path(resume)
    if path.is_file():
        if not path.name.endswith(".safetensors") or ".state." in path.name:
            raise ValueError(f"{path} is not a checkpoint to resume: give a run folder or its "
                             "checkpoints/step_N.safetensors")
        if not _state_path(path).is_file():
            raise FileNotFoundError(f"{path} has no training state {_state_path(path).name} next to it; "
                                    "use it with --init_checkpoint to fine-tune instead")
        return path
    folder = path / "checkpoints"
    found = [p for p in _checkpoints(folder) if _state_path(p).is_file()]
    if not found:
        raise FileNotFoundError(f"no checkpoint to resume in {folder}")
    return found[-1]


def _read_state(path: Path) -> tuple[dict, dict]:
    """(metadata, tensors) of the training state saved next to checkpoint ``path``."""
    state = _state_path(path)
    meta, tensors = read_safetensors(state, "training state")
    missing = [key for key in ("step", "param_groups", "train_config") if key not in meta]
    if missing or "rng.torch" not in tensors:
        raise ValueError(f"{state} is not a training state written by aauformer train "
                         f"(missing {', '.join(missing) or 'rng.torch'})")
    return meta, tensors


def load_training_state(path: Path, optimizer: torch.optim.Optimizer) -> int:
    """Restore the optimizer and RNG states saved next to checkpoint ``path``; returns its step."""
    meta, tensors = _read_state(path)
    groups = json.loads(meta["param_groups"])
    current = optimizer.state_dict()["param_groups"]
    if [g["names"] for g in groups] != [g["names"] for g in current]:
        raise ValueError(f"{path}: the optimizer's parameters do not match this model")
    state = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    for group, saved in zip(current, groups):
        saved["params"] = group["params"]
        saved["betas"] = tuple(saved["betas"])
        # lr and weight decay are the run's settings (the saved ones unless overridden now)
        saved["lr"], saved["weight_decay"] = group["lr"], group["weight_decay"]
    optimizer.load_state_dict({"state": state, "param_groups": groups})
    torch.set_rng_state(tensors["rng.torch"])
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"])
    return int(meta["step"])


def saved_train_config(resume: str) -> dict:
    """The training settings stored with the checkpoint a ``resume`` path refers to."""
    meta, _ = _read_state(_find_checkpoint(resume))
    return json.loads(meta["train_config"])


def _run_folder(cfg: TrainConfig) -> Path:
    if cfg.out is not None:
        return Path(cfg.out)
    if cfg.resume is not None:
        resume = Path(cfg.resume)
        return resume.parent.parent if resume.is_file() else resume
    return Path("runs/train")


def _logs_another_run(out: Path, resume: str) -> bool:
    """Whether ``out`` has a log of a run that did not branch from ``resume`` (an interrupted
    attempt at this same branch, before its first checkpoint, may be run again)."""
    if not (out / "log.csv").exists():
        return False
    try:
        saved = json.loads((out / "config.json").read_text()).get("resume")
    except (OSError, ValueError):
        return True
    return saved is None or Path(saved).resolve() != Path(resume).resolve()


def _prune(folder: Path, keep: int) -> None:
    weights = _checkpoints(folder)
    for old in weights[:-keep] if keep else []:
        old.unlink()
        _state_path(old).unlink(missing_ok=True)


# --- the loop ---------------------------------------------------------------------------------

def _synthetic(cfg: TrainConfig) -> SyntheticConfig:
    return SyntheticConfig(height=cfg.synthetic_size[0], width=cfg.synthetic_size[1],
                           min_disparity=cfg.synthetic_disparity[0], max_disparity=cfg.synthetic_disparity[1])


def _dataset(cfg: TrainConfig):
    transforms = [ViewSwap(cfg.view_swap)] if cfg.augment and cfg.view_swap else []  # first: it mirrors whole views
    transforms += [RandomCrop(*cfg.crop)] if cfg.crop else []
    if cfg.augment:
        transforms += [RightImageJitter(), ColorJitter()]
    return build_dataset(cfg.dataset, cfg.data_root, train=True, split=cfg.split,
                         transform=Compose(*transforms) if transforms else None, synthetic=_synthetic(cfg),
                         length=cfg.synthetic_length, seed=cfg.seed)


def _left_images(dataset) -> set:
    """The left image files of a file-based data set (empty for synthetic pairs)."""
    return {pair.left.resolve() for pair in getattr(dataset, "pairs", ())}


def _datasets(cfg: TrainConfig):
    """(training set, validation set or None). A held-out validation set is drawn from the
    training set with the run's seed, so a resumed run holds out the same pairs."""
    train_set = _dataset(cfg)
    if pairs_with_ground_truth(train_set) == 0:
        raise ValueError(f"the training split of {cfg.dataset} has no ground truth (no pair has a disparity file): "
                         "pass a --split with ground truth")
    if not cfg.val_every:
        return train_set, None
    if cfg.val_holdout:
        kept, held = holdout_indices(len(train_set), cfg.val_holdout, cfg.seed)
        return StereoSubset(train_set, kept, train_set.transform), StereoSubset(train_set, held)
    val_set = build_dataset(cfg.dataset, cfg.data_root, train=False, split=cfg.val_split, synthetic=_synthetic(cfg),
                            length=cfg.val_limit, seed=cfg.seed)
    shared = _left_images(train_set) & _left_images(val_set)
    if shared:
        raise ValueError(f"the validation split of {cfg.dataset} shares {len(shared)} of its {len(val_set)} pairs with "
                         "the training split: pass --val_holdout N to leave N training pairs out (the paper holds out "
                         "20 KITTI pairs) or a disjoint --val_split")
    if pairs_with_ground_truth(val_set) == 0 or not val_set[0]["valid"].any():
        raise ValueError(f"the validation split of {cfg.dataset} has no ground truth (no disparity files, or none "
                         "in its first pair): pass a split with ground truth or --val_holdout N")
    if len(val_set) > cfg.val_limit:
        val_set = StereoSubset(val_set, [i * len(val_set) // cfg.val_limit for i in range(cfg.val_limit)])
    return train_set, val_set


def _validate(model: AAUformer, val_set, cfg: TrainConfig, precision: str, proc: _Process) -> dict:
    """One row of val.csv: image-mean EPE, bad-1, bad-3 and D1 on the data set's masks (the
    ones ``aauformer evaluate`` reports), occlusion IoU where it has occlusion GT. Each rank
    scores every world-th pair; the per-image records are gathered on every rank."""
    start = time.perf_counter()
    max_disp = DEFAULT_MAX_DISP.get(cfg.dataset)
    masks = mask_descriptions(cfg.dataset, max_disp)
    predictor = Predictor(model, cfg.stride, precision)

    def predict(left, right):
        pred = predictor(left, right)
        return pred.disparity, pred.occlusion

    _, records, _ = score_images(val_set, range(proc.rank, len(val_set), proc.world), masks, max_disp, predict,
                                 progress=cfg.progress and proc.rank == 0, desc="validate")
    if proc.world > 1:
        gathered = [None] * proc.world
        dist.all_gather_object(gathered, records)
        records = [record for part in gathered for record in part]
    means = image_means(records)
    if not means["all"]["images"]:
        raise ValueError(f"no validation pair has ground truth to score ({len(val_set)} pairs)")
    row = dict.fromkeys(VAL_COLUMNS[1:], float("nan"))
    for mask in masks:
        row |= {f"{k}_{mask}": means[mask][k] for k in VAL_METRICS}
    if "occ_iou" in means:
        row["occ_iou"] = means["occ_iou"]
    return row | {"seconds": time.perf_counter() - start}


def _best_epe(out: Path, start_step: int) -> float:
    """The lowest validation EPE of the run up to ``start_step``, if checkpoints/best is from it."""
    best, log = out / "checkpoints" / BEST, out / "val.csv"
    if not best.is_file() or not log.is_file():
        return math.inf
    with safe_open(str(best), framework="pt") as f:
        if int(f.metadata().get("step", start_step + 1)) > start_step:
            return math.inf  # from the steps being redone: the next validation replaces it
    epes = [row["epe_all"] for row in read_csv_log(log) if row["step"] <= start_step]
    return min((e for e in epes if math.isfinite(e)), default=math.inf)


def _collate(samples: list[dict]) -> dict:
    sizes = sorted({tuple(sample["left"].shape[-2:]) for sample in samples})
    if len(sizes) > 1:
        shown = ", ".join(f"{h}x{w}" for h, w in sizes)
        raise ValueError(f"a batch mixes image sizes ({shown}): pass --crop HxW, or --batch_size 1 per process")
    return default_collate(samples)


def _per_sample_loss(criterion: AAUformerLoss, outputs: dict, batch: dict) -> dict:
    """Mean over the batch of each sample's loss terms (so the update does not depend on how
    the global batch is split over processes)."""
    n = batch["disp"].shape[0]
    terms = []
    for i in range(n):
        # (a batch of one is passed whole: a slice would keep the loss's plan gradient dense)
        one = outputs if n == 1 else {k: v[i:i + 1] if torch.is_tensor(v) else v for k, v in outputs.items()}
        terms.append(criterion(one, batch["disp"][i:i + 1], batch["occ"][i:i + 1], batch["valid"][i:i + 1]))
    return {k: torch.stack([t[k] for t in terms]).mean() for k in LOSS_TERMS}


def train(cfg: TrainConfig) -> dict:
    """Run training; returns ``{"losses": [total per step run here], "checkpoint": last path}``."""
    proc = _process(cfg.device)
    try:
        return _train(cfg, proc)
    finally:
        if proc.owns_group:
            dist.destroy_process_group()


def _train(cfg: TrainConfig, proc: _Process) -> dict:
    if cfg.cuda_graph and (proc.device.type != "cuda" or proc.world > 1):
        where = f"{proc.world} processes" if proc.world > 1 else f"device {proc.device}"
        raise ValueError(f"--cuda_graph runs on one CUDA device in one process, this run has {where}")
    batch_size = cfg.batch_size or proc.world
    if batch_size % proc.world:
        raise ValueError(f"batch size {batch_size} does not split over {proc.world} processes")
    precision = cfg.precision if cfg.precision != "auto" else ("bf16" if proc.device.type == "cuda" else "fp32")
    backend = None if cfg.backend == "auto" else cfg.backend
    out = _run_folder(cfg)
    ckpt_dir = out / "checkpoints"
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"run folder {out} is an existing file; choose another --out")
    resume_from = _find_checkpoint(cfg.resume) if cfg.resume is not None else None
    holds_checkpoints = any(ckpt_dir.glob("step_*.safetensors"))
    if resume_from is None and holds_checkpoints:
        raise FileExistsError(f"{out} already holds checkpoints; pass --resume {out} or another --out")
    if resume_from is not None and resume_from.parent.resolve() != ckpt_dir.resolve() and (
            holds_checkpoints or _logs_another_run(out, cfg.resume)):
        raise FileExistsError(f"{out} holds another run than the one resumed from {resume_from}: resuming there "
                              "would mix two histories; pass a new --out to branch off")

    torch.manual_seed(cfg.seed)
    if resume_from or cfg.init_checkpoint:
        model = load_checkpoint(resume_from or cfg.init_checkpoint, **{**cfg.model_overrides, "backend": backend})
    else:
        model = build_model(cfg.model, **{**cfg.model_overrides, "backend": backend})
    model.to(proc.device).train()
    optimizer = torch.optim.AdamW(_param_groups(model, cfg), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_step = load_training_state(resume_from, optimizer) if resume_from else 0
    if start_step >= cfg.steps:
        raise ValueError(f"the checkpoint is at step {start_step}; pass --steps larger than that to continue")
    later = [p.name for p in _checkpoints(ckpt_dir) if _step_of(p) > start_step]
    if later:
        raise FileExistsError(f"{ckpt_dir} holds checkpoints after step {start_step} ({', '.join(later)}); resuming "
                              f"there would mix two histories: pass --out NEW_FOLDER to branch off, or remove them")
    net = model
    if proc.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[proc.device.index] if proc.device.type == "cuda" else None)

    dataset, val_set = _datasets(cfg)
    sampler = StreamBatchSampler(len(dataset), cfg.seed, batch_size, proc.rank, proc.world, start_step, cfg.steps)
    # Its own generator: the loader's worker seeds must not consume the global RNG (restored on resume).
    loader = DataLoader(dataset, batch_sampler=sampler, num_workers=cfg.workers, pin_memory=proc.device.type == "cuda",
                        collate_fn=_collate, generator=torch.Generator().manual_seed(cfg.seed))
    criterion = AAUformerLoss()
    decay_every = cfg.lr_decay_every or max(1, math.ceil(len(dataset) / batch_size))
    main = proc.rank == 0
    log = val_log = events = bar = None
    best_epe = math.inf
    if main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
        log = CSVLog(out / "log.csv", LOG_COLUMNS, keep_until=start_step)
        if val_set is not None:
            best_epe = _best_epe(out, start_step)
            val_log = CSVLog(out / "val.csv", VAL_COLUMNS, keep_until=start_step)
        events = EventWriter(out, start_step + 1)
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start_step, disable=not cfg.progress, desc="train", unit="step")
        print(f"training AAUformer ({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters) on "
              f"{cfg.dataset} ({len(dataset)} samples), {proc.world} process(es) on {proc.device}, batch {batch_size}, "
              f"stride {cfg.stride}, {precision}, backend {cfg.backend}, steps {start_step + 1}..{cfg.steps} -> {out}",
              file=sys.stderr)
        if val_set is not None:
            print(f"validating on {len(val_set)} pairs every {cfg.val_every} steps -> {out / 'val.csv'}, "
                  f"{ckpt_dir / BEST} (lowest EPE, all pixels)", file=sys.stderr)

    max_norm = cfg.clip if cfg.clip > 0 else float("inf")

    def gradients(batch: dict) -> tuple[dict, torch.Tensor]:
        """Loss terms and the gradient norm before clipping (of normalised images); the gradients,
        clipped, in .grad."""
        with torch.autocast(proc.device.type, dtype=torch.bfloat16, enabled=precision == "bf16",
                            cache_enabled=not cfg.cuda_graph):
            outputs = net(batch["left"], batch["right"], cfg.stride)
        terms = _per_sample_loss(criterion, outputs, batch)
        terms["total"].backward()
        return terms, torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)

    step_gradients = CudaGraphTrainStep(gradients, model.parameters()) if cfg.cuda_graph else gradients
    losses, checkpoint = [], None
    tick = time.perf_counter()
    try:
        for step, batch in zip(range(start_step + 1, cfg.steps + 1), loader):
            batch = {k: v.to(proc.device, non_blocking=True) for k, v in batch.items() if torch.is_tensor(v)}
            batch["left"], batch["right"] = normalize(batch["left"]), normalize(batch["right"])  # outside a graph
            factor = lr_factor(cfg, step, decay_every)
            for group, base_lr in zip(optimizer.param_groups, (cfg.lr, cfg.head_lr)):
                group["lr"] = base_lr * factor
            if not cfg.cuda_graph:
                optimizer.zero_grad(set_to_none=True)
            terms, grad_norm = step_gradients(batch)
            # Gradients are all-reduced before this point, so every rank takes the same branch.
            skipped = not bool(torch.isfinite(grad_norm))
            if not skipped:
                optimizer.step()
            values = torch.stack([terms[k].detach().float() for k in LOSS_TERMS])
            if proc.world > 1:
                dist.all_reduce(values)
                values /= proc.world
            values = dict(zip(LOSS_TERMS, values.tolist()))
            losses.append(values["total"])
            if main and step % cfg.log_every == 0:
                now = time.perf_counter()
                row = {"step": step, **values, "grad_norm": float(grad_norm), "lr": optimizer.param_groups[0]["lr"],
                       "head_lr": optimizer.param_groups[1]["lr"], "skipped": int(skipped),
                       "samples_per_s": batch_size * cfg.log_every / max(now - tick, 1e-9)}
                tick = now
                log.write(row)
                events.scalars(step, {f"loss/{k}": values[k] for k in LOSS_TERMS} | {
                    "train/grad_norm": row["grad_norm"], "train/lr": row["lr"], "train/samples_per_s": row["samples_per_s"]})
            if main:
                bar.update(1)
                bar.set_postfix(loss=f"{values['total']:.4f}")
            paused = time.perf_counter()  # checkpoints and validation are left out of the throughput
            if step % cfg.save_every == 0 or step == cfg.steps:
                if main:
                    checkpoint = save_training_checkpoint(ckpt_dir / f"step_{step:07d}.safetensors", model, optimizer,
                                                          step, cfg)
                    _prune(ckpt_dir, cfg.keep_checkpoints)
                if proc.world > 1:
                    dist.barrier()
            if val_set is not None and (step % cfg.val_every == 0 or step == cfg.steps):
                row = _validate(model, val_set, cfg, precision, proc)
                if main:
                    val_log.write({"step": step, **row})
                    events.scalars(step, {f"val/{k}": v for k, v in row.items() if math.isfinite(v)})
                    bar.write(f"step {step}: validation EPE {row['epe_all']:.3f} px, D1 {row['d1_all']:.2f} % "
                              f"(all pixels, {len(val_set)} pairs)", file=sys.stderr)
                    if row["epe_all"] < best_epe:
                        best_epe = row["epe_all"]
                        save_checkpoint(model, ckpt_dir / BEST, overwrite=True,
                                        metadata={"step": step, "val_epe_all": best_epe})
            tick += time.perf_counter() - paused
    finally:
        if main:
            bar.close()
            log.close()
            events.close()
            if val_log is not None:
                val_log.close()
    return {"losses": losses, "checkpoint": checkpoint, "out": out}


# --- command line -----------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``aauformer train``. Only options given on the command line are set on the
    namespace; the rest come from :class:`TrainConfig`, or with ``--resume`` from the run."""
    d = TrainConfig()

    def option(*names, **kwargs):
        parser.add_argument(*names, default=argparse.SUPPRESS, **kwargs)

    option("--out", help="run folder: checkpoints/, log.csv, TensorBoard events (default: the resumed run's, "
                         "else runs/train)")
    option("--model", choices=("base", "middle", "large"), help=f"model size (default {d.model})")
    option("--set", dest="model_overrides", action="append", type=parse_override, metavar="KEY=VALUE",
           help="model config override, e.g. --set embed_dim=16 --set num_heads=1,2,4,8 (repeatable)")
    option("--init_checkpoint", help="start from these weights (fine-tuning; fresh optimizer)")
    option("--resume", help="run folder or checkpoints/step_N.safetensors to continue exactly; the run's "
                            "settings are reused, options given here override them (e.g. --steps)")
    option("--dataset", choices=("synthetic", *DATASETS), help=f"default {d.dataset} (needs no files)")
    option("--data_root", help="data set folder")
    option("--split", help="data set split (default: its training split)")
    option("--crop", type=parse_size, metavar="HxW", help="random crop (STTR pretraining: 360x640)")
    option("--no_augment", dest="augment", action="store_false", help="no view swap, colour or right-image jitter")
    option("--view_swap", type=float, metavar="P",
           help=f"probability of swapping the mirrored views where the set has right-view ground truth "
                f"(default {d.view_swap:g}; 0: never)")
    option("--synthetic_size", type=parse_size, metavar="HxW", help="synthetic image size (default 96x160)")
    option("--synthetic_disparity", type=parse_range, metavar="MIN,MAX", help="synthetic disparity range (default 2,24)")
    option("--synthetic_length", type=int, help=f"synthetic pairs per epoch (default {d.synthetic_length})")
    option("--steps", type=int, help=f"total optimizer steps (default {d.steps})")
    option("--batch_size", type=int, help="global batch, split over the processes (default: 1 per process)")
    option("--lr", type=float, help=f"AdamW learning rate outside the regression head (default {d.lr:g})")
    option("--head_lr", type=float, help=f"learning rate of head.* (default {d.head_lr:g})")
    option("--weight_decay", type=float, help=f"default {d.weight_decay:g}")
    option("--lr_decay", type=float, metavar="GAMMA", help="multiply both learning rates by GAMMA every "
                                                          "--lr_decay_every steps (default 1: constant; STTR: 0.99)")
    option("--lr_decay_every", type=int, metavar="N", help="steps between decays (default: one epoch of the "
                                                           "training set)")
    option("--lr_schedule", choices=LR_SCHEDULES,
           help="step: the --lr_decay steps (default); cosine: half a cosine from the rate towards 0 at "
                "--steps (so a resume with more --steps stretches what is left)")
    option("--warmup", type=int, metavar="N", help="raise both rates linearly over the first N steps (default 0)")
    option("--clip", type=float, help=f"max gradient norm, 0 = off (default {d.clip:g})")
    option("--precision", choices=("auto", "fp32", "bf16"), help="auto: bf16 autocast on CUDA, fp32 on CPU")
    option("--cuda_graph", action="store_true",
           help="replay forward, loss and backward from a CUDA graph captured at step 3 (one CUDA process; every "
                "batch the same size, e.g. with --crop): the eager step is bound by the host's kernel launches")
    option("--stride", type=int, choices=STRIDES, help=f"attention stride (default {d.stride})")
    option("--backend", choices=BACKENDS, help="kernel backend (default auto: triton on CUDA, cpp/torch on CPU)")
    option("--device", help="auto, cpu or cuda (under torchrun each rank takes cuda:LOCAL_RANK)")
    option("--seed", type=int, help="model init, data order and augmentation (default 0)")
    option("--workers", type=int, help=f"data loader processes per rank (default {d.workers})")
    option("--save_every", type=int, help=f"checkpoint interval in steps (default {d.save_every})")
    option("--keep_checkpoints", type=int, help="keep only the newest N checkpoints (default: all)")
    option("--log_every", type=int, help="CSV/TensorBoard interval in steps (default 1)")
    option("--no_progress", dest="progress", action="store_false", help="no tqdm progress bar")
    option("--val_every", type=int, metavar="N",
           help="validate every N steps and at the end (default: never): val.csv, val/* TensorBoard scalars, "
                "checkpoints/best.safetensors (lowest EPE over all pixels)")
    option("--val_holdout", type=int, metavar="N", help="validate on N training pairs drawn with --seed and left out "
                                                        "of training (the paper's KITTI fine-tuning holds out 20)")
    option("--val_split", help="validate on this split of --dataset (default: its evaluation split; refused where "
                               "that is the training split)")
    option("--val_limit", type=int, metavar="N", help=f"at most N pairs of the validation split, evenly spaced "
                                                      f"(default {d.val_limit}; a holdout is used whole)")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Defaults, then (with ``--resume``) the resumed run's settings, then the given options."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if hasattr(args, f.name)}
    if "model_overrides" in given:
        given["model_overrides"] = dict(given["model_overrides"])
    if "init_checkpoint" in given and "resume" in given:
        raise ValueError("--init_checkpoint with --resume: a resumed run continues from its own checkpoint "
                         "(use --init_checkpoint to start a new run from other weights)")
    for source in ("init_checkpoint", "resume"):
        if source in given and "model" in given:
            raise ValueError(f"--model with --{source}: the checkpoint's config defines the model "
                             "(--set changes settings that keep its weights, e.g. sinkhorn_iters)")
    values = {}
    if "resume" in given:
        values = saved_train_config(given["resume"])
        values.pop("out", None)  # a copied run folder resumes in place
        values.setdefault("view_swap", 0.0)  # runs saved before the view swap existed keep their stream
        values["crop"] = tuple(values["crop"]) if values.get("crop") else None
    return TrainConfig(**{**values, **given})


def run(args: argparse.Namespace) -> int:
    result = train(config_from_args(args))
    if result["checkpoint"] is not None:
        print(f"last checkpoint: {result['checkpoint']}")
    return 0


if __name__ == "__main__":
    sys.exit(command_main("train"))
