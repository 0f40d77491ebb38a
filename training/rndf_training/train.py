"""Training loop: RNDF or a baseline on a ground-truth dataset, RMSE loss.

    rndf-train fit --data data/iiwa-train --arch rndf --k 64 --out runs/iiwa-rndf-k64

The loss is the paper's RMSE over every (sample, link) output. ``--close-weight W`` makes it
a weighted RMSE, sqrt(sum w e^2 / sum w), with w = W for the outputs whose true distance is
within 100 mm (the "close" points of the paper's table) and 1 for the others: most of a
link's outputs are far from it (about 80 % here), so the plain RMSE spends most of its
gradient where the errors are smallest. The validation RMSE in the log stays unweighted;
the best checkpoint is chosen by the weighted one (the objective, ``val_objective_mm``).
``--link-weights W0,...,W(L-1)`` multiplies each link's outputs' weights by its own factor
(all 1 by default), to spend the shared backbone's capacity where a link's error is largest:
Adam scales each parameter's step by its own gradient's size, so the factor changes only the
parameters shared between links (the backbone and the feature passed on along the chain).

Validation runs every epoch on configurations held out from training (so the
validation q were never seen); the best model by validation RMSE is kept as
``OUT/best.safetensors`` (a full checkpoint), the full training state as
``OUT/state.pt`` (model, optimiser, schedule, RNG, history) after every epoch, so
``--resume`` continues exactly where an interrupted run stopped. ``OUT/log.csv``
holds one row per epoch (and TensorBoard logs go to ``OUT/tb`` when installed).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rndf.checkpoint import Checkpoint, RobotInfo, save_checkpoint
from rndf.device import resolve_device
from rndf.domain import Domain
from rndf.networks import DistanceNetwork, NetworkConfig, build_network, count_parameters
from rndf.robot import RobotDescription
from rndf_training.dataset import Dataset
from rndf_training.thresholds import CLOSE_M

__all__ = ["TrainConfig", "TrainingData", "describe_hardware", "fit", "select_device"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run. Saved into the checkpoint."""

    arch: str = "rndf"  # rndf | multihead | njsdf
    k: int = 64  # RNDF feature size
    epochs: int = 100  # upper bound; early stopping may end sooner
    # batch, peak rate and clipping: both 2.0.0 bundled models' recipe (K=64 1.30 mm close in 150
    # epochs, K=128 1.10). The 1.x stages' 4,096 at 2e-3 unclipped was stable but far too slow;
    # 1,024 at 5e-3 unclipped spiked until the validation error was lost for tens of epochs;
    # clipped, K=64 spiked twice in 150 epochs and K=128 16 times, recovering each time
    # (docs/models/README.md, "Batch size and learning rate")
    batch_size: int = 1024  # (q, p) samples per step
    lr: float = 5e-3  # peak learning rate (Adam), cosine-decayed to lr * final_lr_ratio
    final_lr_ratio: float = 0.01
    warmup_steps: int = 500  # linear warm-up from 0
    weight_decay: float = 0.0
    clip_grad_norm: float = 0.5  # rescale a step's gradient to at most this global L2 norm; 0 = off
    close_weight: float = 1.0  # loss weight of outputs with |d| <= 100 mm (others 1); 1 = plain RMSE
    link_weights: tuple[float, ...] = ()  # per-link factor on the loss weights; () = all 1
    # sampling: the (q, p) samples within 100 mm of any of these links (indices) appear
    # oversample_factor times in each epoch's pool, the others once; () = uniform sampling
    oversample_links: tuple[int, ...] = ()
    oversample_factor: int = 1
    epoch_samples: int = 0  # samples per epoch; 0 = the whole training split
    val_fraction: float = 0.02  # of configurations, held out for validation
    val_max_samples: int = 400_000  # cap on validation samples per evaluation
    patience: int = 15  # early stop after this many epochs without a better validation RMSE
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    threads: int = 0  # torch CPU threads; 0 = torch's default
    max_minutes: float = 0.0  # stop (resumably) after this much training time in all runs; 0 = no limit
    run_minutes: float = 0.0  # stop (resumably) after this much training time in this run; 0 = no limit
    compile: bool = False  # torch.compile the training forward (about 1.3x on CPU here)
    # RNDF on the CPU: loss and gradients by the C kernel (rndf_training.native_step); "auto"
    # where it builds, "on" fails where it does not, "off" is torch's autograd
    native: str = "auto"
    model_id: str = ""  # default: {robot}-{arch}[-k{K}]
    model_version: str = "1.0.0"

    def __post_init__(self) -> None:  # any sequence of numbers -> a tuple of floats, comparable on resume
        object.__setattr__(self, "link_weights", tuple(float(w) for w in self.link_weights))
        object.__setattr__(self, "oversample_links", tuple(int(i) for i in self.oversample_links))

    def network_config(self, n_joints: int, n_links: int) -> NetworkConfig:
        return NetworkConfig(arch=self.arch, n_joints=n_joints, n_links=n_links, k=self.k)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def select_device(name: str) -> torch.device:
    """``auto`` -> cuda:N when available, else cpu (:func:`rndf.device.resolve_device`, the
    server's too); a CUDA device that is not there raises DeviceUnavailable, a ValueError."""
    return resolve_device(name)


class TrainingData:
    """A dataset in memory as flat tensors, split by configuration into train / validation.

    q: (C, m); points: (C, P, 3); sdf: (C, P, L). A sample index i means configuration
    i // P, point i % P.
    """

    def __init__(self, dataset: Dataset, val_fraction: float, seed: int, device: torch.device):
        arrays = dataset.load(("q", "points", "sdf"))
        C, P = arrays["points"].shape[:2]
        self.P = P
        self.q = torch.from_numpy(arrays["q"]).to(device)
        self.points = torch.from_numpy(arrays["points"].reshape(C * P, 3)).to(device)
        self.sdf = torch.from_numpy(arrays["sdf"].reshape(C * P, -1)).to(device)
        order = np.random.default_rng(seed).permutation(C)
        n_val = max(1, round(val_fraction * C)) if C > 1 else 0
        self.val_configs = np.sort(order[:n_val])
        self.train_configs = np.sort(order[n_val:])
        if len(self.train_configs) == 0:
            raise ValueError(f"the dataset has {C} configuration(s): too few to hold out validation")

    def sample_indices(self, configs: np.ndarray) -> torch.Tensor:
        """All sample indices of the given configurations, (len(configs) * P,) int64."""
        c = torch.from_numpy(configs).long()
        return (c[:, None] * self.P + torch.arange(self.P)[None, :]).reshape(-1)

    def batch(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """index (B,) sample indices -> q (B, m), p (B, 3), d (B, L)."""
        index = index.to(self.points.device)
        return self.q[index // self.P], self.points[index], self.sdf[index]


def loss_weights(d: torch.Tensor, close_weight: float,
                 link_weights: torch.Tensor | None = None) -> torch.Tensor | None:
    """The loss weight of each output, d (B, L) true distances -> (B, L): close_weight where
    |d| <= 100 mm, 1 elsewhere, times link_weights (L,) where given; None where every weight
    is 1 (the plain RMSE)."""
    if close_weight == 1.0 and link_weights is None:
        return None
    weights = torch.where(d.abs() <= CLOSE_M, close_weight, 1.0).to(d.dtype)  # (B, L)
    if link_weights is not None:
        weights = weights * link_weights.to(device=d.device, dtype=d.dtype)[None, :]
    return weights


def link_weight_tensor(link_weights: tuple[float, ...], n_links: int) -> torch.Tensor | None:
    """TrainConfig.link_weights checked against the robot's link count -> (L,) float64, or
    None where there are none (every link weighs 1)."""
    if not link_weights:
        return None
    if len(link_weights) != n_links:
        raise ValueError(f"link_weights has {len(link_weights)} values; the robot has {n_links} "
                         "links, one weight each")
    if not all(w > 0 and math.isfinite(w) for w in link_weights):
        raise ValueError(f"link_weights must be positive numbers, got {list(link_weights)}")
    if all(w == 1.0 for w in link_weights):
        return None
    return torch.tensor(link_weights, dtype=torch.float64)


def sampling_pool(data: TrainingData, train_index: torch.Tensor, links: tuple[int, ...],
                  factor: int) -> torch.Tensor:
    """The sample indices each epoch draws from, (N,) int64: train_index, plus factor - 1 more
    copies of the samples whose true distance to any of ``links`` is within 100 mm (so that
    they are drawn about factor times as often); train_index itself without links."""
    if not links:
        return train_index
    n_links = data.sdf.shape[1]
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 2:
        raise ValueError(f"oversample_factor must be a whole number of at least 2 with "
                         f"oversample_links, got {factor!r}")
    if not all(0 <= i < n_links for i in links) or len(set(links)) != len(links):
        raise ValueError(f"oversample_links must be distinct link indices in 0..{n_links - 1}, "
                         f"got {list(links)}")
    columns, chunk_size = list(links), 1 << 22  # chunks: (chunk_size, L) sdf rows gathered at a time
    close = torch.zeros(len(train_index), dtype=torch.bool)
    for start in range(0, len(train_index), chunk_size):
        chunk = train_index[start:start + chunk_size].to(data.sdf.device)
        close[start:start + len(chunk)] = (data.sdf[chunk][:, columns].abs() <= CLOSE_M).any(1).cpu()
    favoured = train_index[close]
    logger.info("oversampling %d of %d training samples (within 100 mm of links %s) %dx",
                len(favoured), len(train_index), list(links), factor)
    return torch.cat([train_index, favoured.repeat(factor - 1)])


@torch.no_grad()
def evaluate_rmse(network: DistanceNetwork, data: TrainingData, index: torch.Tensor,
                  batch_size: int = 16384, close_weight: float = 1.0,
                  link_weights: torch.Tensor | None = None) -> dict:
    """RMSE (mm) over all links, close (|d| <= 100 mm) and far points, and per link; and the
    training objective, the RMSE weighted by close_weight on the close outputs and by
    link_weights (L,) on each link's."""
    was_training = network.training
    network.eval()
    L = data.sdf.shape[1]
    sq_sum = torch.zeros(L, dtype=torch.float64)
    sq_close, n_close = torch.zeros(L, dtype=torch.float64), torch.zeros(L, dtype=torch.float64)
    for start in range(0, len(index), batch_size):
        q, p, d = data.batch(index[start:start + batch_size])
        err = (network(q, p) - d).double().cpu() ** 2  # (B, L)
        close = (d.abs() <= CLOSE_M).cpu()
        sq_sum += err.sum(0)
        sq_close += (err * close).sum(0)
        n_close += close.sum(0)
    network.train(was_training)
    n = len(index)
    n_far = n - n_close
    per_link = torch.sqrt(sq_sum / n) * 1e3
    close_sq, far_sq = sq_close.sum(), (sq_sum - sq_close).sum()
    rmse_mm = float(torch.sqrt(sq_sum.sum() / (n * L)) * 1e3)
    if close_weight == 1.0 and link_weights is None:
        objective_mm = rmse_mm
    else:
        per_link_weight = torch.ones(L, dtype=torch.float64) if link_weights is None else link_weights
        # per link (L,): the weighted sum of squared errors and the sum of the weights
        weighted_sq = close_weight * sq_close + (sq_sum - sq_close)
        weight_sum = close_weight * n_close + n_far
        objective_mm = float(torch.sqrt((per_link_weight * weighted_sq).sum()
                                        / (per_link_weight * weight_sum).sum()) * 1e3)
    return {
        "objective_mm": objective_mm,
        "rmse_mm": rmse_mm,
        "rmse_close_mm": float(torch.sqrt(close_sq / n_close.sum().clamp(min=1)) * 1e3),
        "rmse_far_mm": float(torch.sqrt(far_sq / n_far.sum().clamp(min=1)) * 1e3),
        "per_link_rmse_mm": [float(x) for x in per_link],
    }


def _lr_factor(step: int, total: int, config: TrainConfig) -> float:
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    progress = min(1.0, (step - config.warmup_steps) / max(1, total - config.warmup_steps))
    r = config.final_lr_ratio
    return r + (1 - r) * 0.5 * (1 + math.cos(math.pi * progress))


def describe_hardware(device: torch.device) -> str:
    """Processor or GPU name and the torch thread count, for reports."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads"


@dataclass
class _Progress:
    """Where a run stands: saved in ``state.pt`` after every epoch, restored by ``--resume``."""

    epoch: int = 0
    best_rmse: float = math.inf  # the best validation objective (mm)
    best_epoch: int = -1
    train_seconds: float = 0.0  # training time of all runs so far
    history: list[dict] = dataclasses.field(default_factory=list)


@dataclass
class _Optimisation:
    """The network's optimiser and what drives it: the learning-rate schedule, the generator
    of each epoch's sample order, and the C kernel's loss where it computes the gradients."""

    native_loss: Any  # rndf_training.native_step.NativeLoss, or None: torch's autograd
    parameters: list[torch.Tensor]  # what the optimiser steps (with the C kernel: one flat tensor)
    optimizer: torch.optim.Adam
    scheduler: torch.optim.lr_scheduler.LambdaLR
    generator: torch.Generator
    fused: bool

    @property
    def gradients(self) -> str:
        """Which computes the gradients, for the reports."""
        return "rndf C kernel" if self.native_loss is not None else "torch autograd"


LOG_FIELDS = ["epoch", "lr", "train_rmse_mm", "val_rmse_mm", "val_rmse_close_mm", "val_rmse_far_mm",
              "val_objective_mm", "seconds", "samples_per_s"]
# the settings a --resume may change; any other change is refused
RESUMABLE_CHANGES = {"epochs", "max_minutes", "patience", "threads", "device", "compile", "native",
                     "model_version", "close_weight", "link_weights", "run_minutes", "clip_grad_norm"}


def fit(
    data_dir: str | os.PathLike,
    out: str | os.PathLike,
    config: TrainConfig,
    *,
    resume: bool = False,
    progress: bool = True,
    on_epoch: Callable[[dict], None] | None = None,
) -> dict:
    """Train; returns the summary written to ``OUT/summary.json``."""
    out = Path(out)
    state_path = out / "state.pt"
    _check_settings(out, state_path, config, resume)
    if config.threads:
        torch.set_num_threads(config.threads)
    device = select_device(config.device)
    dataset = Dataset(data_dir)
    robot = _dataset_robot(dataset)
    torch.manual_seed(config.seed)
    data = TrainingData(dataset, config.val_fraction, config.seed, device)
    domain = Domain.from_points(data.points)  # the box the model is trained in (rndf.domain)
    train_index = data.sample_indices(data.train_configs)
    val_index = _validation_index(data, config)

    link_weights = link_weight_tensor(config.link_weights, robot.n_links)  # (L,) float64 or None
    # the training steps' copy, on the labels' device and dtype (so loss_weights copies nothing)
    step_link_weights = None if link_weights is None else link_weights.to(data.sdf.device, data.sdf.dtype)
    network = build_network(config.network_config(robot.n_joints, robot.n_links)).to(device)
    pool, epoch_samples, steps_per_epoch, opt = _optimisation(network, device, config, data, train_index)

    run = _restore(state_path, device, config, dataset, data_dir, network, opt) if resume else _Progress()
    out.mkdir(parents=True, exist_ok=True)

    model_id = config.model_id or (f"{robot.name}-{config.arch}"
                                   + (f"-k{config.k}" if config.arch == "rndf" else ""))
    dataset_record = _dataset_record(dataset, data_dir)
    writer = _tensorboard(out / "tb")
    log_path = out / "log.csv"
    fields = _open_log(log_path)

    # The compiled module shares parameters with `network`; checkpoints use `network`.
    train_forward = torch.compile(network) if config.compile else network
    started = time.perf_counter()
    seconds_before_this_run = run.train_seconds
    stop_reason = "epochs"
    network.train()
    while run.epoch < config.epochs:
        reason = _stop_reason(config, run, seconds_before_this_run)
        if reason is not None:
            stop_reason = reason
            break
        t0 = time.perf_counter()
        sq_sum, n_seen = _train_epoch(train_forward, data, pool, epoch_samples, steps_per_epoch, config,
                                      step_link_weights, opt, run.epoch, progress)
        seconds = time.perf_counter() - t0
        run.train_seconds += seconds
        run.epoch += 1
        val = evaluate_rmse(network, data, val_index, close_weight=config.close_weight,
                            link_weights=link_weights)
        row = _epoch_row(run.epoch, opt, sq_sum, n_seen, seconds, val)
        run.history.append({**row, "val_per_link_rmse_mm": val["per_link_rmse_mm"]})
        _report_epoch(row, val, log_path, fields, writer, progress)
        improved = val["objective_mm"] < run.best_rmse
        if improved:
            run.best_rmse, run.best_epoch = val["objective_mm"], run.epoch
            training_record = _training_record(config, run, device, opt, network)
            save_checkpoint(Checkpoint(
                network=network, model_id=model_id, model_version=config.model_version,
                robot=RobotInfo.from_description(robot), dataset=dataset_record, domain=domain,
                training={**training_record, "validation": val},
            ), out / "best.safetensors")
        _save_state(state_path, _state(config, network, opt, run, dataset))
        if on_epoch is not None:
            on_epoch(row)
    if writer is not None:
        writer.close()
    summary = {
        "out": str(out),
        "model_id": model_id,
        "stop_reason": stop_reason,
        "epochs_done": run.epoch,
        "best_epoch": run.best_epoch,
        "best_val_rmse_mm": run.best_rmse,
        "train_seconds": run.train_seconds,
        "wall_seconds_this_run": time.perf_counter() - started,
        "hardware": describe_hardware(device),
        "gradients": opt.gradients,
        "parameters": count_parameters(network),
        "config": config.to_dict(),
        "dataset": dataset_record,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


# ------------------------------------------------------------------ setup and resume
def _check_settings(out: Path, state_path: Path, config: TrainConfig, resume: bool) -> None:
    """Refuse a run that would overwrite another, a --resume of nothing and bad loss settings."""
    if state_path.exists() and not resume:
        raise ValueError(f"{out} already holds a training run; pass --resume to continue it "
                         "or choose another --out")
    if resume and not state_path.exists():
        raise ValueError(f"--resume: {state_path} does not exist")
    if not (config.close_weight > 0 and math.isfinite(config.close_weight)):
        raise ValueError(f"close_weight must be a positive number, got {config.close_weight}")
    if not (config.clip_grad_norm >= 0 and math.isfinite(config.clip_grad_norm)):
        raise ValueError(f"clip_grad_norm must be 0 (off) or a positive number, got {config.clip_grad_norm}")


def _dataset_robot(dataset: Dataset) -> RobotDescription:
    """The robot of the dataset's URDF (its metadata goes into the checkpoint), checked to be the
    URDF the dataset was made from."""
    robot_spec = dataset.manifest["robot"]["spec"]
    robot = RobotDescription.load(robot_spec, geometry=dataset.manifest["robot"].get("geometry"))
    if robot.urdf_sha256 != dataset.manifest["robot"]["urdf_sha256"]:
        raise ValueError(f"the dataset was made from another URDF of {robot_spec!r} than the one "
                         "installed here")
    return robot


def _validation_index(data: TrainingData, config: TrainConfig) -> torch.Tensor:
    """The validation configurations' sample indices, a seeded subset of at most
    config.val_max_samples of them (in order)."""
    val_index = data.sample_indices(data.val_configs)
    if len(val_index) > config.val_max_samples:
        keep = torch.from_numpy(np.random.default_rng(config.seed + 1).choice(
            len(val_index), config.val_max_samples, replace=False))
        val_index = val_index[keep.sort().values]
    return val_index


def _optimisation(network: DistanceNetwork, device: torch.device, config: TrainConfig,
                  data: TrainingData, train_index: torch.Tensor
                  ) -> tuple[torch.Tensor, int, int, _Optimisation]:
    """The optimiser, the epochs' sampling pool (N,) and their length: (pool, samples per epoch,
    steps per epoch, optimisation)."""
    # fused: one kernel for all parameters (0.5 ms a step for K=64 on this CPU, against 7 ms
    # for the per-tensor loop: a fifth of a step with the C kernel's gradients)
    fused = device.type in ("cpu", "cuda")
    native_loss = _native_loss(network, device, config)
    # with the C kernel, one flat tensor holding every parameter (rndf_training.native_step)
    parameters = list(network.parameters()) if native_loss is None else native_loss.parameters()
    optimizer = torch.optim.Adam(parameters, lr=config.lr, weight_decay=config.weight_decay, fused=fused)
    pool = sampling_pool(data, train_index, config.oversample_links, config.oversample_factor)  # (N,)
    epoch_samples = config.epoch_samples or len(train_index)
    steps_per_epoch = max(1, epoch_samples // config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: _lr_factor(step, total_steps, config))
    generator = torch.Generator().manual_seed(config.seed)
    return pool, epoch_samples, steps_per_epoch, _Optimisation(
        native_loss=native_loss, parameters=parameters, optimizer=optimizer, scheduler=scheduler,
        generator=generator, fused=fused)


def _restore(state_path: Path, device: torch.device, config: TrainConfig, dataset: Dataset,
             data_dir: str | os.PathLike, network: DistanceNetwork, opt: _Optimisation) -> _Progress:
    """Load ``state.pt`` into the network, optimiser, schedule and RNGs; refuses other settings
    than those a resume may change, and another dataset. Returns where the run stood."""
    state = torch.load(state_path, map_location=device, weights_only=False)
    saved = {**TrainConfig().to_dict(), **state["config"]}  # settings newer than the run: defaults
    changed = sorted(k for k, v in config.to_dict().items() if saved[k] != v)
    if set(changed) - RESUMABLE_CHANGES:
        raise ValueError(f"--resume with other settings: {changed}; only {sorted(RESUMABLE_CHANGES)} "
                         "may change")
    trained_on = state.get("dataset_sha256")
    if trained_on is not None and trained_on != dataset.manifest_sha256:
        raise ValueError(f"--resume: {data_dir} is not the dataset this run was trained on "
                         f"(manifest sha256 {dataset.manifest_sha256[:12]}, the run's "
                         f"{trained_on[:12]}); regenerate it with the same command and seed")
    network.load_state_dict(state["network"])
    # saved per parameter of the network whichever computed the gradients
    opt.optimizer.load_state_dict(state["optimizer"] if opt.native_loss is None
                                  else opt.native_loss.flat_optimizer_state(state["optimizer"]))
    for group in opt.optimizer.param_groups:  # a saved state brings its own (older runs: unfused)
        group["fused"], group["foreach"] = opt.fused or None, None
    opt.scheduler.load_state_dict(state["scheduler"])
    opt.generator.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])
    run = _Progress(epoch=state["epoch"], best_rmse=state["best_rmse"], best_epoch=state["best_epoch"],
                    train_seconds=state["train_seconds"], history=state["history"])
    logger.info("resumed %s at epoch %d (best %.3f mm)", state_path.parent, run.epoch, run.best_rmse)
    if {"close_weight", "link_weights"} & set(changed):  # another objective: its best starts afresh
        logger.info("loss weights changed (close %g -> %g, links %s -> %s): the best "
                    "checkpoint is chosen anew", saved["close_weight"], config.close_weight,
                    list(saved["link_weights"]) or "all 1", list(config.link_weights) or "all 1")
        run.best_rmse, run.best_epoch = math.inf, -1
    return run


def _dataset_record(dataset: Dataset, data_dir: str | os.PathLike) -> dict:
    """What the checkpoint and the summary say about the training data."""
    return {
        "manifest_sha256": dataset.manifest_sha256,
        "path": str(data_dir),
        "seed": dataset.manifest["seed"],
        "n_configs": dataset.manifest["n_configs"],
        "n_samples": dataset.n_samples,
        "sampler": dataset.manifest["sampler"],
    }


# -------------------------------------------------------------------------- epochs
def _stop_reason(config: TrainConfig, run: _Progress, seconds_before_this_run: float) -> str | None:
    """Why the run stops before its next epoch (a time budget, early stopping), or None."""
    if config.max_minutes and run.train_seconds >= 60 * config.max_minutes:
        return "time budget"
    if config.run_minutes and run.train_seconds - seconds_before_this_run >= 60 * config.run_minutes:
        return "time budget of this run"
    if run.epoch - run.best_epoch > config.patience and run.best_epoch >= 0:
        return "early stop"
    return None


def _train_epoch(train_forward: Callable, data: TrainingData, pool: torch.Tensor, epoch_samples: int,
                 steps_per_epoch: int, config: TrainConfig, step_link_weights: torch.Tensor | None,
                 opt: _Optimisation, epoch: int, progress: bool) -> tuple[float, int]:
    """One epoch of steps over a fresh draw of the pool; returns (the sum over samples of each
    step's mean squared error, samples seen)."""
    from tqdm import tqdm

    order = pool[torch.randperm(len(pool), generator=opt.generator)[:epoch_samples]]
    sq_sum, n_seen = 0.0, 0
    bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{config.epochs}",
               disable=not progress, leave=False, unit="step")
    for step in bar:
        q, p, d = data.batch(order[step * config.batch_size:(step + 1) * config.batch_size])
        weights = loss_weights(d, config.close_weight, step_link_weights)  # (B, L) or None
        if opt.native_loss is not None:
            mse = opt.native_loss(q, p, d, weights) ** 2  # sets the gradients of the RMSE
        else:
            sq_err = (train_forward(q, p) - d) ** 2
            mse = torch.mean(sq_err) if weights is None else (weights * sq_err).sum() / weights.sum()
            loss = torch.sqrt(mse)  # RMSE, the paper's loss (weighted by --close/link-weights)
            opt.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        if config.clip_grad_norm:
            torch.nn.utils.clip_grad_norm_(opt.parameters, config.clip_grad_norm, foreach=True)
        opt.optimizer.step()
        opt.scheduler.step()
        sq_sum += float(mse.detach()) * len(q)
        n_seen += len(q)
        if step % 50 == 0:
            bar.set_postfix(train_mm=f"{1e3 * math.sqrt(sq_sum / n_seen):.2f}")
    return sq_sum, n_seen


def _epoch_row(epoch: int, opt: _Optimisation, sq_sum: float, n_seen: int, seconds: float,
               val: dict) -> dict:
    """The epoch's row of log.csv (and of the history, TensorBoard and on_epoch)."""
    return {
        "epoch": epoch,
        "lr": opt.scheduler.get_last_lr()[0],
        "train_rmse_mm": 1e3 * math.sqrt(sq_sum / max(n_seen, 1)),
        "val_rmse_mm": val["rmse_mm"],
        "val_rmse_close_mm": val["rmse_close_mm"],
        "val_rmse_far_mm": val["rmse_far_mm"],
        "val_objective_mm": val["objective_mm"],
        "seconds": seconds,
        "samples_per_s": n_seen / seconds,
    }


# ------------------------------------------------------------- logs and checkpoints
def _open_log(log_path: Path) -> list[str]:
    """log.csv's columns: a new log gets LOG_FIELDS as its header, a resumed run keeps its
    log's own (older logs have fewer)."""
    fields = list(LOG_FIELDS)
    if log_path.exists():
        with open(log_path, newline="") as f:
            fields = next(csv.reader(f), None) or fields
    else:
        with open(log_path, "w", newline="") as f:
            csv.writer(f).writerow(fields)
    return fields


def _report_epoch(row: dict, val: dict, log_path: Path, fields: list[str], writer: Any,
                  progress: bool) -> None:
    """The epoch's row into log.csv and TensorBoard, and its line on stdout with progress."""
    with open(log_path, "a", newline="") as f:
        csv.writer(f).writerow([row[k] for k in fields])
    if writer is not None:
        for k, v in row.items():
            if k != "epoch":
                writer.add_scalar(k, v, row["epoch"])
    if progress:
        print(f"epoch {row['epoch']}: train {row['train_rmse_mm']:.3f} mm, val {val['rmse_mm']:.3f} mm "
              f"(close {val['rmse_close_mm']:.3f}, far {val['rmse_far_mm']:.3f}), "
              f"{row['samples_per_s']:,.0f} samples/s", flush=True)


def _training_record(config: TrainConfig, run: _Progress, device: torch.device, opt: _Optimisation,
                     network: DistanceNetwork) -> dict:
    """The checkpoint's training record (its validation figures are added beside it)."""
    return {
        "config": config.to_dict(),
        "epochs_done": run.epoch,
        "best_epoch": run.best_epoch,
        "best_val_rmse_mm": run.best_rmse,
        "train_seconds": run.train_seconds,
        "hardware": describe_hardware(device),
        "gradients": opt.gradients,
        "device": str(device),
        "torch": torch.__version__,
        "parameters": count_parameters(network),
    }


def _state(config: TrainConfig, network: DistanceNetwork, opt: _Optimisation, run: _Progress,
           dataset: Dataset) -> dict:
    """Everything --resume needs, for state.pt."""
    return {
        "config": config.to_dict(),
        "network": network.state_dict(),
        "optimizer": (opt.optimizer.state_dict() if opt.native_loss is None
                      else opt.native_loss.per_parameter_optimizer_state(opt.optimizer.state_dict())),
        "scheduler": opt.scheduler.state_dict(),
        "generator": opt.generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "epoch": run.epoch,
        "best_rmse": run.best_rmse,
        "best_epoch": run.best_epoch,
        "history": run.history,
        "train_seconds": run.train_seconds,
        "dataset_sha256": dataset.manifest_sha256,
    }


def _native_loss(network: DistanceNetwork, device: torch.device, config: TrainConfig):
    """The C kernel's RMSE and gradients (rndf_training.native_step) where config.native and
    the network and device allow it, else None (torch's autograd)."""
    if config.native not in ("auto", "on", "off"):
        raise ValueError(f"native must be auto, on or off, got {config.native!r}")
    if config.native == "off":
        return None
    from rndf.native import NativeUnavailable
    from rndf.networks import RNDF

    reason = None
    if not isinstance(network, RNDF):
        reason = f"it takes RNDF networks, not {type(network).__name__}"
    elif device.type != "cpu":
        reason = f"it runs on the CPU, not {device}"
    else:
        from rndf_training.native_step import NativeLoss

        try:
            return NativeLoss(network, threads=torch.get_num_threads())
        except NativeUnavailable as e:
            reason = str(e)
    if config.native == "on":
        raise ValueError(f"--native on: the C kernel cannot train here: {reason}")
    logger.info("training with torch's autograd (the C kernel cannot: %s)", reason)
    return None


def _save_state(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def _tensorboard(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(path))
