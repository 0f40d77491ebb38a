"""What one ``rndf-bench`` run measures: its settings and the batch sizes of a full and a quick run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["FULL_BATCHES", "QUICK_BATCHES", "Settings"]

FULL_BATCHES = (1, 16, 256, 1024, 4096, 16384, 100_000)
QUICK_BATCHES = (1, 256, 16384)


@dataclass(frozen=True)
class Settings:
    data: Path
    models: tuple[Path, ...]
    out: Path
    quick: bool
    batches: tuple[int, ...]
    devices: tuple[str, ...]
    threads: int
    exact_samples: int
    min_time_s: float
    grpc: bool
    exact: bool
    seed: int
    latency_requests: int
    server_args: tuple[str, ...] = ()
    fast_workers: int = 0
