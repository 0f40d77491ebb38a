"""``state.pt``: where a run stands and everything ``--resume`` needs to continue it exactly."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from rndf.networks import DistanceNetwork
from rndf_training.dataset import Dataset
from rndf_training.train.config import TrainConfig
from rndf_training.train.optimisation import Optimisation

__all__ = ["RESUMABLE_CHANGES", "Progress", "read_state", "restore_state", "save_state", "training_state"]

logger = logging.getLogger(__name__)

# the settings a --resume may change; any other change is refused
RESUMABLE_CHANGES = {"epochs", "max_minutes", "patience", "threads", "device", "compile", "native",
                     "model_version", "close_weight", "link_weights", "run_minutes", "clip_grad_norm"}


@dataclass
class Progress:
    """Where a run stands: saved in ``state.pt`` after every epoch, restored by ``--resume``."""

    epoch: int = 0
    best_rmse: float = math.inf  # the best validation objective (mm)
    best_epoch: int = -1
    train_seconds: float = 0.0  # training time of all runs so far
    history: list[dict] = dataclasses.field(default_factory=list)


def restore_state(state_path: Path, device: torch.device, config: TrainConfig, dataset: Dataset,
                  data_dir: str | os.PathLike, network: DistanceNetwork, opt: Optimisation,
                  state: dict | None = None) -> Progress:
    """Load ``state.pt`` into the network, optimiser, schedule and RNGs; refuses other settings
    than those a resume may change, and another dataset. Returns where the run stood.
    ``state``: state.pt's contents read already (under torchrun, rank 0's, sent to every rank)."""
    if state is None:
        state = read_state(state_path, device)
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
    run = Progress(epoch=state["epoch"], best_rmse=state["best_rmse"], best_epoch=state["best_epoch"],
                    train_seconds=state["train_seconds"], history=state["history"])
    logger.info("resumed %s at epoch %d (best %.3f mm)", state_path.parent, run.epoch, run.best_rmse)
    if {"close_weight", "link_weights"} & set(changed):  # another objective: its best starts afresh
        logger.info("loss weights changed (close %g -> %g, links %s -> %s): the best "
                    "checkpoint is chosen anew", saved["close_weight"], config.close_weight,
                    list(saved["link_weights"]) or "all 1", list(config.link_weights) or "all 1")
        run.best_rmse, run.best_epoch = math.inf, -1
    return run


def read_state(state_path: Path, device: torch.device | str) -> dict:
    """state.pt's contents, its tensors on ``device``."""
    return torch.load(state_path, map_location=device, weights_only=False)


def training_state(config: TrainConfig, network: DistanceNetwork, opt: Optimisation, run: Progress,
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


def save_state(path: Path, state: dict) -> None:
    """Write state.pt whole or not at all (a temporary file, then a rename)."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
