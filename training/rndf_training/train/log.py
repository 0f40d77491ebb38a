"""The per-epoch log: ``log.csv``, TensorBoard (when installed) and a line on stdout."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

__all__ = ["LOG_FIELDS", "log_epoch", "open_log", "tensorboard_writer"]

LOG_FIELDS = ["epoch", "lr", "train_rmse_mm", "val_rmse_mm", "val_rmse_close_mm", "val_rmse_far_mm",
              "val_objective_mm", "seconds", "samples_per_s"]


def open_log(log_path: Path) -> list[str]:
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


def log_epoch(row: dict, val: dict, log_path: Path, fields: list[str], writer: Any,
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


def tensorboard_writer(path: Path) -> Any:
    """A TensorBoard SummaryWriter into ``path``, or None where tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(path))
