"""The training loop: set up (or resume) a run, then epoch after epoch train, validate, log,
keep the best checkpoint and save the state, until the epochs, a time budget or early
stopping end it. Under torchrun, every rank trains on its share of each global batch
(rndf_training.train.distributed) and rank 0 alone writes the run's files and its progress."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from rndf.bounds import bounds_from_robot, default_slack
from rndf.checkpoint import Checkpoint, RobotInfo, save_checkpoint
from rndf.domain import Domain
from rndf.networks import DistanceNetwork, build_network, count_parameters
from rndf.robot import RobotDescription
from rndf_training.dataset import Dataset
from rndf_training.train.config import TrainConfig, default_model_id
from rndf_training.train.data import TrainingData
from rndf_training.train.device import describe_hardware, select_device
from rndf_training.train.distributed import Distributed, process_group
from rndf_training.train.log import log_epoch, open_log, tensorboard_writer
from rndf_training.train.loss import evaluate_rmse, link_weight_tensor, loss_weights
from rndf_training.train.optimisation import Optimisation, build_optimisation
from rndf_training.train.state import Progress, read_state, restore_state, save_state, training_state

__all__ = ["fit"]


def fit(
    data_dir: str | os.PathLike,
    out: str | os.PathLike,
    config: TrainConfig,
    *,
    resume: bool = False,
    progress: bool = True,
    on_epoch: Callable[[dict], None] | None = None,
) -> dict:
    """Train; returns the summary written to ``OUT/summary.json``. Under torchrun (WORLD_SIZE > 1)
    every rank runs this and returns the summary; rank 0 writes OUT and, with ``progress``,
    prints (``on_epoch`` is called on every rank)."""
    with process_group(select_device(config.device)) as (distributed, device):
        return _fit(data_dir, Path(out), config, resume=resume, progress=progress and distributed.is_main,
                    on_epoch=on_epoch, distributed=distributed, device=device)


def _fit(data_dir: str | os.PathLike, out: Path, config: TrainConfig, *, resume: bool, progress: bool,
         on_epoch: Callable[[dict], None] | None, distributed: Distributed, device: torch.device) -> dict:
    """fit's work, on this rank's device among ``distributed``'s ranks."""
    state_path = out / "state.pt"
    distributed.from_main(lambda: _check_settings(out, state_path, config, resume))
    if config.batch_size < distributed.world_size:
        raise ValueError(f"batch_size {config.batch_size} is smaller than the {distributed.world_size} "
                         "processes that share each batch")
    if config.threads:
        torch.set_num_threads(config.threads)
    dataset = Dataset(data_dir)
    robot = _dataset_robot(dataset)
    torch.manual_seed(config.seed)
    data = TrainingData(dataset, config.val_fraction, config.seed, device)
    domain = Domain.from_points(data.points)  # the box the model is trained in (rndf.domain)
    link_bounds = bounds_from_robot(robot, default_slack({}))  # spheres for culling (rndf.bounds)
    train_index = data.sample_indices(data.train_configs)
    val_index = _validation_index(data, config)

    link_weights = link_weight_tensor(config.link_weights, robot.n_links)  # (L,) float64 or None
    # the training steps' copy, on the labels' device and dtype (so loss_weights copies nothing)
    step_link_weights = None if link_weights is None else link_weights.to(data.sdf.device, data.sdf.dtype)
    network = build_network(config.network_config(robot.n_joints, robot.n_links)).to(device)
    pool, epoch_samples, steps_per_epoch, opt = build_optimisation(network, device, config, data, train_index)

    run = Progress()
    if resume:  # under torchrun, rank 0 reads state.pt (its machine holds OUT) and sends it to every rank
        state = distributed.from_main(lambda: read_state(state_path, "cpu")) if distributed.active else None
        run = restore_state(state_path, device, config, dataset, data_dir, network, opt, state=state)
    distributed.broadcast_parameters(opt.parameters)  # every rank starts from rank 0's weights
    if distributed.is_main:
        out.mkdir(parents=True, exist_ok=True)

    model_id = config.model_id or default_model_id(robot.name, config, out)
    dataset_record = _dataset_record(dataset, data_dir)
    writer = tensorboard_writer(out / "tb") if distributed.is_main else None
    log_path = out / "log.csv"
    fields = open_log(log_path) if distributed.is_main else []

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
                                      step_link_weights, opt, run.epoch, progress, distributed)
        seconds = distributed.all_reduce_max(time.perf_counter() - t0)  # the same on every rank
        run.train_seconds += seconds
        run.epoch += 1
        val = evaluate_rmse(network, data, val_index, close_weight=config.close_weight,
                            link_weights=link_weights, distributed=distributed)
        row = _epoch_row(run.epoch, opt, sq_sum, n_seen, seconds, val)
        run.history.append({**row, "val_per_link_rmse_mm": val["per_link_rmse_mm"]})
        if distributed.is_main:
            log_epoch(row, val, log_path, fields, writer, progress)
        improved = val["objective_mm"] < run.best_rmse
        if improved:
            run.best_rmse, run.best_epoch = val["objective_mm"], run.epoch
        if improved and distributed.is_main:
            training_record = _training_record(config, run, device, opt, network, distributed)
            save_checkpoint(Checkpoint(
                network=network, model_id=model_id, model_version=config.model_version,
                robot=RobotInfo.from_description(robot), dataset=dataset_record, domain=domain,
                link_bounds=link_bounds, training={**training_record, "validation": val},
            ), out / "best.safetensors")
        if distributed.is_main:
            save_state(state_path, training_state(config, network, opt, run, dataset))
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
        "processes": distributed.world_size,
        "parameters": count_parameters(network),
        "config": config.to_dict(),
        "dataset": dataset_record,
    }
    if distributed.is_main:
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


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


def _stop_reason(config: TrainConfig, run: Progress, seconds_before_this_run: float) -> str | None:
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
                 opt: Optimisation, epoch: int, progress: bool, distributed: Distributed
                 ) -> tuple[float, int]:
    """One epoch of steps over a fresh draw of the pool; returns (the sum over samples of each
    step's mean squared error, samples seen). Under torchrun each rank steps on its slice of
    each global batch, with the global batch's RMSE gradient (all ranks the same)."""
    from tqdm import tqdm

    # an epoch longer than the pool (a small dataset) draws several permutations in a row;
    # one permutation, the same draws as before, when the pool holds the epoch
    draws = -(-epoch_samples // len(pool))
    order = torch.cat([pool[torch.randperm(len(pool), generator=opt.generator)]
                       for _ in range(draws)])[:epoch_samples]
    sq_sum, n_seen = 0.0, 0
    bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{config.epochs}",
               disable=not progress, leave=False, unit="step")
    for step in bar:
        batch_index = order[step * config.batch_size:(step + 1) * config.batch_size]  # (B,) global
        q, p, d = data.batch(distributed.share(batch_index))  # this rank's (B / world,) of it
        weights = loss_weights(d, config.close_weight, step_link_weights)  # (B, L) or None
        if opt.native_loss is not None:
            mse = opt.native_loss(q, p, d, weights) ** 2  # sets the gradients of the RMSE
        else:
            sq_err = (train_forward(q, p) - d) ** 2
            mse = torch.mean(sq_err) if weights is None else (weights * sq_err).sum() / weights.sum()
            loss = torch.sqrt(mse)  # RMSE, the paper's loss (weighted by --close/link-weights)
            opt.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        if distributed.active:  # the global batch's RMSE gradient, on every rank
            rmse = float(torch.sqrt(mse.detach()))
            weight_sum = d.numel() if weights is None else float(weights.sum(dtype=torch.float64))
            gradients = [param.grad for param in opt.parameters]
            sse, weight_sum = distributed.reduce_rmse_gradients(gradients, rmse, weight_sum)
            mse = torch.tensor(sse / weight_sum)
        if config.clip_grad_norm:
            torch.nn.utils.clip_grad_norm_(opt.parameters, config.clip_grad_norm, foreach=True)
        opt.optimizer.step()
        opt.scheduler.step()
        sq_sum += float(mse.detach()) * len(batch_index)
        n_seen += len(batch_index)
        if step % 50 == 0:
            bar.set_postfix(train_mm=f"{1e3 * math.sqrt(sq_sum / n_seen):.2f}")
    return sq_sum, n_seen


def _epoch_row(epoch: int, opt: Optimisation, sq_sum: float, n_seen: int, seconds: float,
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


def _training_record(config: TrainConfig, run: Progress, device: torch.device, opt: Optimisation,
                     network: DistanceNetwork, distributed: Distributed) -> dict:
    """The checkpoint's training record (its validation figures are added beside it)."""
    return {
        "config": config.to_dict(),
        "epochs_done": run.epoch,
        "best_epoch": run.best_epoch,
        "best_val_rmse_mm": run.best_rmse,
        "train_seconds": run.train_seconds,
        "hardware": describe_hardware(device),
        "gradients": opt.gradients,
        "processes": distributed.world_size,
        "device": str(device),
        "torch": torch.__version__,
        "parameters": count_parameters(network),
    }
