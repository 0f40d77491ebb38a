"""One benchmark run: the shared samples, every measurement the settings ask for, the targets,
and the three output files."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rndf_training.bench.exact import bench_exact
from rndf_training.bench.in_process import bench_models
from rndf_training.bench.plot import write_plot
from rndf_training.bench.report import write_json, write_markdown
from rndf_training.bench.samples import load_samples
from rndf_training.bench.server_run import bench_grpc
from rndf_training.bench.settings import Settings
from rndf_training.bench.targets import evaluate_targets
from rndf_training.bench.timing import load_average

__all__ = ["run_benchmark"]


def run_benchmark(settings: Settings, record: Callable[[str], None] = lambda s: None) -> dict:
    import torch

    if settings.threads:
        torch.set_num_threads(settings.threads)
    settings.out.mkdir(parents=True, exist_ok=True)
    n = max(settings.batches)
    samples = load_samples(settings.data, n, settings.seed)
    meta = {
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "fast_workers": settings.fast_workers,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "load_average_start": load_average(),
        "data": str(settings.data),
        "dataset_manifest_sha256": samples["dataset"].manifest_sha256,
        "n_samples": n,
        "quick": settings.quick,
        "batches": list(settings.batches),
        "devices": list(settings.devices),
        "models": [str(m) for m in settings.models],
        "seed": settings.seed,
    }
    results: dict[str, Any] = {"meta": meta, "notes": []}
    started = time.perf_counter()
    results["models"] = bench_models(settings, samples, record)
    if settings.exact:
        results["exact"] = bench_exact(settings, samples, record)
        results["notes"] += results["exact"].get("notes", [])
        if results["exact"].get("skipped"):
            results["notes"].append(f"exact methods skipped: {results['exact']['skipped']}")
    if settings.grpc:
        try:
            results["grpc"] = bench_grpc(settings, samples, record)
        except (RuntimeError, OSError) as exc:
            results["grpc"] = {"skipped": str(exc)}
            results["notes"].append(f"gRPC skipped: {exc}")
    meta["load_average_end"] = load_average()
    meta["seconds"] = time.perf_counter() - started
    results["targets"] = evaluate_targets(results)
    write_json(results, settings.out / "results.json")
    write_markdown(results, settings.out / "results.md")
    write_plot(results, settings.out / "time_per_sample.png")
    return results


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"
