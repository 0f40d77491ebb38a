"""One evaluation of a checkpoint on a held-out dataset: distances, Jacobians, isosurfaces and the
record of what was evaluated on what, as one JSON-safe dict."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from rndf.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from rndf.networks import count_parameters
from rndf.robot import RobotDescription
from rndf_training.dataset import Dataset
from rndf_training.evaluate.composite import (
    CompositeCheckpoint,
    CompositeNetwork,
    is_composite,
    load_composite_for_eval,
)
from rndf_training.evaluate.config import EvalConfig
from rndf_training.evaluate.field import GroundTruth
from rndf_training.evaluate.inference import evaluate_distances, param_dtype
from rndf_training.evaluate.isosurface import isosurface_panel
from rndf_training.evaluate.jacobian import jacobian_agreement, select_jacobian_samples
from rndf_training.evaluate.loading import check_dataset_matches, load_robot_for
from rndf_training.evaluate.metrics import PAPER_TABLE_I

__all__ = ["Evaluation", "evaluate_checkpoint"]

logger = logging.getLogger(__name__)


class Evaluation(NamedTuple):
    """results: the JSON-safe report; iso_panels: :func:`isosurface_panel` dicts."""

    results: dict[str, Any]
    iso_panels: list[dict[str, Any]]


def evaluate_checkpoint(model: str | os.PathLike, data: str | os.PathLike, *,
                        device: str = "auto", config: EvalConfig | None = None,
                        robot: str | os.PathLike | None = None) -> Evaluation:
    """Evaluate the checkpoint at ``model`` on the dataset at ``data`` (see the module
    docstring). Raises CheckpointError / DatasetError / ValueError with a clear message
    for a missing or bad model, dataset, or a robot mismatch."""
    from rndf_training.ground_truth import RobotDistanceField
    from rndf_training.train import describe_hardware, select_device

    config = config or EvalConfig()
    started = time.perf_counter()
    torch_device = select_device(device)
    if not Path(model).is_file():
        raise CheckpointError(f"model not found: {model}")
    checkpoint: Checkpoint | CompositeCheckpoint
    if is_composite(model):  # <id>.composite.json: several networks joined (rndf.composite)
        dataset = Dataset(data)
        checkpoint = load_composite_for_eval(model, dataset, torch_device)
    else:
        checkpoint = load_checkpoint(model, device=torch_device)
        dataset = Dataset(data)
        check_dataset_matches(checkpoint, dataset)
    network = checkpoint.network.eval()
    cfg = checkpoint.config
    manifest = dataset.manifest
    train_sha, held_out, same_seed = _held_out(checkpoint, dataset, data)

    distance, timing = evaluate_distances(network, dataset, device=torch_device, config=config)

    description: RobotDescription | None = None
    field = None
    if config.jacobian_samples or config.iso_configs:
        description = load_robot_for(checkpoint, dataset, robot)
        field = RobotDistanceField(description)

    jacobian = None
    # a chain without joints (the Allegro palm) has no dd/dq to check
    if config.jacobian_samples and len(dataset.joint_names):
        t0 = time.perf_counter()
        jacobian = _jacobian_check(network, field, dataset, config, torch_device)
        timing["jacobian_seconds"] = time.perf_counter() - t0

    panels: list[dict[str, Any]] = []
    if config.iso_configs:
        t0 = time.perf_counter()
        panels = _isosurface_panels(network, description, field, dataset, config, torch_device)
        timing["isosurface_seconds"] = time.perf_counter() - t0
    timing["total_seconds"] = time.perf_counter() - started

    results = {
        "format": "rndf-evaluation",
        "model": {
            "path": str(model),
            "model_id": checkpoint.model_id,
            "model_version": checkpoint.model_version,
            "network": cfg.to_dict(),
            "parameters": (network.parameter_count() if isinstance(network, CompositeNetwork)
                           else count_parameters(network)),
            "robot": checkpoint.robot.name,
            "urdf_sha256": checkpoint.robot.urdf_sha256,
            "training_dataset_sha256": train_sha,
        },
        "dataset": {
            "path": str(data),
            "manifest_sha256": dataset.manifest_sha256,
            "seed": manifest.get("seed"),
            "n_configs": manifest.get("n_configs"),
            "points_per_config": manifest.get("points_per_config"),
            "n_samples": dataset.n_samples,
            "held_out": held_out,
            "same_seed_as_training": same_seed,
            "link_names": list(dataset.link_names),
        },
        "device": str(torch_device),
        "hardware": describe_hardware(torch_device),
        "dtype": str(param_dtype(network)).replace("torch.", ""),
        "torch": torch.__version__,
        "settings": config.to_dict(),
        "distance": distance,
        "jacobian": jacobian,
        "isosurface": [_panel_summary(panel) for panel in panels],
        "paper_table_i": _paper_figures(checkpoint),
        "timing": timing,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return Evaluation(results, panels)


def _held_out(checkpoint: Checkpoint, dataset: Dataset, data: str | os.PathLike
              ) -> tuple[str | None, bool | None, bool]:
    """(the training set's manifest sha256, whether ``dataset`` is another set (None: unknown),
    whether it has the training set's seed), with a warning where the figures are not held out."""
    train_sha = checkpoint.dataset.get("manifest_sha256")
    held_out = None if train_sha is None else train_sha != dataset.manifest_sha256
    if held_out is False:
        logger.warning("%s is the model's training dataset: the figures are not held-out", data)
    train_seed, seed = checkpoint.dataset.get("seed"), dataset.manifest.get("seed")
    same_seed = held_out is not False and train_seed is not None and train_seed == seed
    if same_seed:
        # shard i of any dataset is drawn from SeedSequence([seed, i]): same seed, same samples
        logger.warning("%s has the seed of the model's training data (%s): its shards may repeat "
                       "training samples", data, train_seed)
    return train_sha, held_out, same_seed


def _jacobian_check(network: torch.nn.Module, field: GroundTruth, dataset: Dataset, config: EvalConfig,
                    device: torch.device) -> dict[str, Any]:
    """:func:`jacobian_agreement` on config.jacobian_samples seeded samples of ``dataset``."""
    q, p, sdf = select_jacobian_samples(dataset, config.jacobian_samples, seed=config.seed,
                                        min_m=config.jacobian_min_m, max_m=config.jacobian_max_m)
    jacobian = jacobian_agreement(network, field, q, p, sdf, dataset.link_names,
                                  h=config.jacobian_h, min_m=config.jacobian_min_m,
                                  max_m=config.jacobian_max_m, device=device)
    jacobian["seed"] = config.seed
    return jacobian


def _isosurface_panels(network: torch.nn.Module, description: RobotDescription, field: GroundTruth,
                       dataset: Dataset, config: EvalConfig, device: torch.device) -> list[dict[str, Any]]:
    """:func:`isosurface_panel` for config.iso_configs seeded configurations of ``dataset``."""
    q_all = dataset.load(("q",))["q"]
    rng = np.random.default_rng(config.seed)
    picks = np.sort(rng.choice(len(q_all), size=min(config.iso_configs, len(q_all)), replace=False))
    panels = []
    for c in picks:
        panel = isosurface_panel(network, description, q_all[c], ground_truth=field,
                                 resolution=config.iso_resolution, margin_m=config.iso_margin_m,
                                 device=device, chunk_size=config.chunk_size)
        panel["config_index"] = int(c)
        panels.append(panel)
    return panels


def _panel_summary(panel: dict[str, Any]) -> dict[str, Any]:
    """An isosurface panel's figures for report.json (its triangles are for the figure only)."""
    return {"config_index": panel["config_index"], "q": [float(x) for x in panel["q"]],
            "resolution": panel["resolution"],
            "model_triangles": len(panel["model_triangles"]),
            "inside_fraction_model": panel["inside_fraction_model"],
            "inside_fraction_exact": panel["inside_fraction_exact"],
            "voxel_iou": panel["voxel_iou"], "seconds": panel["seconds"]}


def _paper_figures(checkpoint: Checkpoint) -> dict[str, float] | None:
    """The paper's Table I row of the checkpoint's architecture, for the iiwa (7 joints, 8 links)."""
    cfg = checkpoint.config
    if checkpoint.robot.name == "iiwa" and cfg.n_joints == 7 and cfg.n_links == 8:
        return PAPER_TABLE_I.get((cfg.arch, cfg.k if cfg.arch == "rndf" else None))
    return None
