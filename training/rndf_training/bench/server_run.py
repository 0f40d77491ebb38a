"""RNDF through the gRPC server on loopback: an ``rndf-server`` subprocess, paired and cloud
requests one at a time, latency percentiles, the server's own time per call and its RSS."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rndf.ports import free_port
from rndf_training.bench.settings import Settings
from rndf_training.bench.timing import measure, measure_side_by_side

__all__ = ["bench_grpc"]


def _server_command() -> list[str]:
    script = Path(sys.executable).with_name("rndf-server")
    if script.is_file():
        return [str(script)]
    found = shutil.which("rndf-server")
    if found:
        return [found]
    return [sys.executable, "-c", "import sys; from rndf_server.main import main; sys.exit(main())"]


def _handler_seconds(metrics_port: int, method: str) -> tuple[float, float] | None:
    """(sum, count) of the server's rndf_request_seconds for ``method``, from its
    Prometheus endpoint; None if it cannot be read."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5) as reply:
            text = reply.read().decode()
    except OSError:
        return None
    found = {}
    for family in text_string_to_metric_families(text):
        if family.name == "rndf_request_seconds":
            for sample in family.samples:
                if sample.labels.get("method") == method and sample.name.endswith(("_sum", "_count")):
                    found[sample.name.rsplit("_", 1)[1]] = sample.value
    return (found["sum"], found["count"]) if len(found) == 2 else None


def _mean_ms(before: tuple[float, float] | None, after: tuple[float, float] | None) -> float | None:
    """Mean seconds per call between two (sum, count) readings, in ms."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1]) * 1e3


def _rss_mb(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM (peak) of a process, MB (MiB), from /proc."""
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0]) / 1024
    except OSError:
        pass
    return out


@contextlib.contextmanager
def _server(
    model_paths: Sequence[Path], threads: int, log_path: Path, extra: Sequence[str] = ()
) -> Iterator[tuple]:
    """An ``rndf-server`` subprocess on a free loopback port, serving ``model_paths``."""
    from rndf_client import DistanceClient

    with tempfile.TemporaryDirectory(prefix="rndf-bench-models-") as model_dir:
        for i, path in enumerate(model_paths):
            os.symlink(Path(path).resolve(), Path(model_dir) / f"{i:02d}-{Path(path).name}")
        port = free_port()
        address = f"127.0.0.1:{port}"
        command = [
            *_server_command(),
            "--address",
            address,
            "--model-dir",
            model_dir,
            "--device",
            "cpu",
            "--require-models",
            *extra,
        ]
        if threads:
            command += ["--torch-threads", str(threads)]
        with open(log_path, "w") as log:
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        client = DistanceClient(address, timeout=120.0)
        try:
            deadline = time.monotonic() + 120
            while True:
                if process.poll() is not None:
                    raise RuntimeError(f"rndf-server exited with {process.returncode}; see {log_path}")
                try:
                    models = client.list_models(timeout=2.0)
                    break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)
            yield client, process, models
        finally:
            client.close()
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


def bench_grpc(settings: Settings, samples: dict[str, Any], record: Callable[[str], None]) -> dict:
    """Paired and cloud requests through a loopback server, one request at a time."""
    from rndf.checkpoint import load_checkpoint
    from rndf.fast import fast_evaluator

    results: dict[str, Any] = {"requests": []}
    log_path = settings.out / "server.log"
    n_samples = samples["q"].shape[0]
    sizes = (1, 16384) if settings.quick else (1, 1024, 16384, 65536)
    sizes = sorted({min(size, n_samples) for size in sizes})  # a small sample set: its size
    server_args = [*settings.server_args]
    if settings.fast_workers:
        server_args += ["--compute-workers", str(settings.fast_workers)]
    results["server_args"] = list(server_args)
    metrics_port = free_port()  # the server's own time per call, beside the client's
    server_args += ["--metrics-port", str(metrics_port)]
    with _server(settings.models, settings.threads, log_path, server_args) as (
        client,
        process,
        models,
    ):
        results["rss_after_start_mb"] = _rss_mb(process.pid)
        results["models"] = [m.id for m in models.models] if hasattr(models, "models") else []
        for path in settings.models:
            checkpoint = load_checkpoint(path)
            model_id = checkpoint.model_id
            fast = fast_evaluator(checkpoint.network, workers=settings.fast_workers)
            rows = _paired_rows(client, fast, model_id, samples, sizes, settings)
            # cloud: 1 configuration x 1,000 points (latency), and 16 x 1,024 (throughput)
            rows.append(_cloud_latency_row(client, model_id, samples, settings, metrics_port))
            rows.append(_cloud_throughput_row(client, model_id, samples, settings))
            # the server's answers against the fast path in process
            results.setdefault("max_abs_diff_vs_in_process_m", {})[model_id] = _max_abs_diff(
                client, fast, model_id, samples
            )
            for row in rows:
                record(
                    f"gRPC {model_id} {row['mode']} {row['configs']}x{row['points']}"
                    f"{' +jacobian' if row['jacobian'] else ''}: p50 {row['latency_p50_ms']:.3f} ms, "
                    f"{row['us_per_sample']:.3f} us/sample"
                )
            results["requests"].extend(rows)
        results["rss_mb"] = _rss_mb(process.pid)
    results["server_log"] = str(log_path)
    return results


def _paired_rows(client: Any, fast: Any, model_id: str, samples: dict[str, Any], sizes: Sequence[int],
                 settings: Settings) -> list[dict]:
    """Paired requests of each size, values and values + dd/dq, each timed beside the same
    batch through the fast path in this process."""
    import torch

    rows = []
    for jac in (False, True):
        for size in sizes:
            q, p = samples["q"][:size], samples["p"][:size]
            q_t, p_t = torch.from_numpy(q), torch.from_numpy(p)
            # the same batch in this process, in alternating runs: the share of
            # in-process speed that the service keeps, at one state of the machine
            in_process = fast.distance_and_jacobian if jac else fast.distance
            times = measure_side_by_side(
                {
                    "grpc": (
                        lambda q=q, p=p, jac=jac, model_id=model_id: client.distance(
                            q, p, mode="paired", jacobian=jac, model_id=model_id
                        ),
                        settings.min_time_s,
                        3,
                    ),
                    "in_process": (
                        lambda fn=in_process, q_t=q_t, p_t=p_t: fn(q_t, p_t),
                        settings.min_time_s,
                        3,
                    ),
                }
            )
            t, t_in = times["grpc"], times["in_process"]
            rows.append(
                {
                    "model_id": model_id,
                    "mode": "paired",
                    "configs": size,
                    "points": 1,
                    "samples": size,
                    "jacobian": jac,
                    "latency_p50_ms": t["median_s"] * 1e3,
                    "us_per_sample": t["median_s"] / size * 1e6,
                    "samples_per_s": size / t["median_s"],
                    "in_process_samples_per_s": size / t_in["median_s"],
                }
            )
    return rows


def _cloud_latency_row(client: Any, model_id: str, samples: dict[str, Any], settings: Settings,
                       metrics_port: int) -> dict:
    """1 configuration x 1,000 points, settings.latency_requests times: latency percentiles and
    the server's own mean time per call."""
    cloud_p = samples["p"][:1000]
    lat = []
    q1 = samples["q"][:1]
    client.distance(q1, cloud_p, mode="cloud", model_id=model_id)
    handled_before = _handler_seconds(metrics_port, "Distance")
    for _ in range(settings.latency_requests):
        t0 = time.perf_counter()
        client.distance(q1, cloud_p, mode="cloud", model_id=model_id)
        lat.append(time.perf_counter() - t0)
    handled_after = _handler_seconds(metrics_port, "Distance")
    lat_ms = np.array(lat) * 1e3
    return {
        "model_id": model_id,
        "mode": "cloud",
        "configs": 1,
        "points": len(cloud_p),
        "samples": len(cloud_p),
        "jacobian": False,
        "latency_p50_ms": float(np.percentile(lat_ms, 50)),
        "latency_p90_ms": float(np.percentile(lat_ms, 90)),
        "latency_p99_ms": float(np.percentile(lat_ms, 99)),
        "server_handler_mean_ms": _mean_ms(handled_before, handled_after),
        "requests": len(lat),
        "us_per_sample": float(np.median(lat_ms)) * 1e3 / len(cloud_p),
        "samples_per_s": len(cloud_p) / (float(np.median(lat_ms)) * 1e-3),
    }


def _cloud_throughput_row(client: Any, model_id: str, samples: dict[str, Any], settings: Settings) -> dict:
    """16 configurations x 1,024 points: throughput."""
    n_samples = samples["q"].shape[0]
    n_points = min(1024, n_samples)
    q16, p_cloud = samples["q"][:16], samples["p"][:n_points]
    t = measure(
        lambda q16=q16, p_cloud=p_cloud, model_id=model_id: client.distance(
            q16, p_cloud, mode="cloud", model_id=model_id
        ),
        min_time=settings.min_time_s,
        min_reps=3,
    )
    return {
        "model_id": model_id,
        "mode": "cloud",
        "configs": 16,
        "points": n_points,
        "samples": 16 * n_points,
        "jacobian": False,
        "latency_p50_ms": t["median_s"] * 1e3,
        "us_per_sample": t["median_s"] / (16 * n_points) * 1e6,
        "samples_per_s": 16 * n_points / t["median_s"],
    }


def _max_abs_diff(client: Any, fast: Any, model_id: str, samples: dict[str, Any]) -> float:
    """Max |d| difference between the server's answers and the fast path's in this process,
    on the first 16,384 samples."""
    import torch

    n_samples = samples["q"].shape[0]
    size = min(16384, n_samples)
    got = client.distance(samples["q"][:size], samples["p"][:size], mode="paired", model_id=model_id)
    want = fast.distance(torch.from_numpy(samples["q"][:size]), torch.from_numpy(samples["p"][:size]))
    return float(np.abs(got.d - want.numpy()).max())
