"""The optimiser of a run: Adam over the network's parameters (or the C kernel's flat tensor), the
warm-up and cosine learning-rate schedule, and the generator of each epoch's sample order."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import torch

from rndf.networks import DistanceNetwork
from rndf_training.train.config import TrainConfig
from rndf_training.train.data import TrainingData, sampling_pool

__all__ = ["Optimisation", "build_optimisation", "lr_factor", "native_loss_for"]

logger = logging.getLogger(__name__)


@dataclass
class Optimisation:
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


def build_optimisation(network: DistanceNetwork, device: torch.device, config: TrainConfig,
                       data: TrainingData, train_index: torch.Tensor
                       ) -> tuple[torch.Tensor, int, int, Optimisation]:
    """The optimiser, the epochs' sampling pool (N,) and their length: (pool, samples per epoch,
    steps per epoch, optimisation)."""
    # fused: one kernel for all parameters (0.5 ms a step for K=64 on this CPU, against 7 ms
    # for the per-tensor loop: a fifth of a step with the C kernel's gradients)
    fused = device.type in ("cpu", "cuda")
    native_loss = native_loss_for(network, device, config)
    # with the C kernel, one flat tensor holding every parameter (rndf_training.native_step)
    parameters = list(network.parameters()) if native_loss is None else native_loss.parameters()
    optimizer = torch.optim.Adam(parameters, lr=config.lr, weight_decay=config.weight_decay, fused=fused)
    pool = sampling_pool(data, train_index, config.oversample_links, config.oversample_factor)  # (N,)
    epoch_samples = config.epoch_samples or len(train_index)
    steps_per_epoch = max(1, epoch_samples // config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, total_steps, config))
    generator = torch.Generator().manual_seed(config.seed)
    return pool, epoch_samples, steps_per_epoch, Optimisation(
        native_loss=native_loss, parameters=parameters, optimizer=optimizer, scheduler=scheduler,
        generator=generator, fused=fused)


def lr_factor(step: int, total: int, config: TrainConfig) -> float:
    """The learning rate of ``step`` of ``total`` as a fraction of config.lr: a linear warm-up, then
    a cosine decay to config.final_lr_ratio."""
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    progress = min(1.0, (step - config.warmup_steps) / max(1, total - config.warmup_steps))
    r = config.final_lr_ratio
    return r + (1 - r) * 0.5 * (1 + math.cos(math.pi * progress))


def native_loss_for(network: DistanceNetwork, device: torch.device, config: TrainConfig) -> Any:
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
