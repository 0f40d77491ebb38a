"""``rndf-bench``: RNDF against the exact reference, side by side, on one shared sample set.

    rndf-bench --data data/iiwa-test                      # bundled models, full run (minutes)
    rndf-bench --data data/iiwa-test --quick              # under a minute
    rndf-bench --data data/iiwa-test --models a.safetensors b.safetensors --out bench-results

One set of (q, p) samples is drawn from a held-out dataset (exact labels) and every method
is measured on it, in microseconds per (q, p) sample with all L links:

- RNDF in process, ``eager`` (the plain PyTorch network: values called on the whole batch,
  derivatives through ``distance_and_jacobian`` in the server's eager chunks) and ``fast``
  (``rndf.fast``), values and values + dd/dq, over batch sizes 1 .. 100,000, on CPU and on
  CUDA when present;
- RNDF through the gRPC server on loopback (a subprocess ``rndf-server``): paired and cloud
  requests, latency percentiles, the server's RSS;
- exact distance per sample over all links in a Python loop: python-fcl against each link's
  convex hull (GJK, the paper's baseline) and against the link mesh (BVH), and coal likewise
  when it is installed; the batched forward kinematics is included in their time;
- the accuracy of each against the dataset's exact labels (RMSE overall, close |d| <= 100 mm
  and far, max error, sign errors), so that the convex-hull shortcut's own error shows.

Writes ``results.json``, ``results.md`` and ``time_per_sample.png`` to ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import platform
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main", "run_benchmark"]

logger = logging.getLogger(__name__)

FULL_BATCHES = (1, 16, 256, 1024, 4096, 16384, 100_000)
QUICK_BATCHES = (1, 256, 16384)
CLOSE_M = 0.1  # |d| <= 100 mm is "close" (FACTS.md 1)
PAPER = {  # FACTS.md 1: batch 100,000, all 8 links, us per sample
    "RNDF K=64 CPU (paper, 16 cores)": 3.03,
    "RNDF K=64 GPU (paper, RTX 3070)": 0.183,
    "GJK 8 hulls (paper, literature)": 4.8,
}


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


# --------------------------------------------------------------------------- timing
def _timed(fn: Callable[[], Any], sync: Callable[[], None] | None) -> float:
    """Seconds of one call of ``fn`` (``sync`` after it: a CUDA device's queue)."""
    t0 = time.perf_counter()
    fn()
    if sync:
        sync()
    return time.perf_counter() - t0


def _summary(times: list[float]) -> dict[str, float]:
    return {"median_s": statistics.median(times), "min_s": min(times), "reps": len(times)}


def _measure(
    fn: Callable[[], Any],
    *,
    min_time: float,
    min_reps: int = 3,
    max_reps: int = 10_000,
    sync: Callable[[], None] | None = None,
) -> dict[str, float]:
    """Call ``fn`` once to warm up, then until ``min_time`` seconds and ``min_reps`` calls
    have passed; returns the median and the best seconds per call."""
    _timed(fn, sync)
    times: list[float] = []
    started = time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - started < min_time and len(times) < max_reps):
        times.append(_timed(fn, sync))
    return _summary(times)


def _measure_side_by_side(
    plans: dict[Any, tuple[Callable[[], Any], float, int]],
    *,
    run_s: float = 0.02,
    max_reps: int = 10_000,
    sync: Callable[[], None] | None = None,
) -> dict[Any, dict[str, float]]:
    """Like ``_measure`` for several functions at once, ``plans[key] = (fn, min_time,
    min_reps)``, in rounds: each round calls every function in a run of calls (about
    ``run_s`` seconds, at least 2), until every function has had its time and repetitions;
    so a slow spell of a shared machine hits all of them alike. The first call of each run
    is not counted: it pays for what the previous function left behind (torch's OpenMP
    threads spin-wait for milliseconds after every parallel op, on the cores the next
    function needs; caches). Returns ``_measure``'s dict per key."""
    run_length = {}
    for key, (fn, _, _) in plans.items():  # warm-up, and the length of a run
        run_length[key] = 1 + max(1, min(1000, math.ceil(run_s / max(_timed(fn, sync), 1e-7))))
    times: dict[Any, list[float]] = {key: [] for key in plans}

    def done(key: Any) -> bool:
        _, min_time, min_reps = plans[key]
        return len(times[key]) >= max_reps or (len(times[key]) >= min_reps and sum(times[key]) >= min_time)

    while not all(done(key) for key in plans):
        for key, (fn, _, _) in plans.items():
            _timed(fn, sync)  # the run's first call, not counted
            times[key] += [_timed(fn, sync) for _ in range(run_length[key] - 1)]
    return {key: _summary(t) for key, t in times.items()}


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# --------------------------------------------------------------------------- samples
def load_samples(data: Path, n: int, seed: int) -> dict[str, Any]:
    """``n`` (q, p, sdf) samples drawn without replacement (with, if the set is smaller)."""
    from rndf_training.dataset import Dataset

    dataset = Dataset(data)
    arrays = dataset.load(("q", "points", "sdf"))
    q, points, sdf = arrays["q"], arrays["points"], arrays["sdf"]
    n_configs, n_points = points.shape[:2]
    total = n_configs * n_points
    rng = np.random.default_rng(seed)
    index = rng.choice(total, size=n, replace=total < n)
    return {
        "dataset": dataset,
        "q": np.ascontiguousarray(q[index // n_points], np.float32),  # (n, m)
        "p": np.ascontiguousarray(points.reshape(-1, 3)[index], np.float32),  # (n, 3)
        "sdf": np.ascontiguousarray(sdf.reshape(total, -1)[index], np.float64),  # (n, L)
        "index": index,
    }


def accuracy(pred: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """Errors of predicted against exact signed distances, (n, L) each, metres."""
    err = np.asarray(pred, np.float64) - truth
    close = np.abs(truth) <= CLOSE_M
    sign_errors = int(((pred < 0) != (truth < 0)).sum())

    def rmse(mask: np.ndarray | None = None) -> float | None:
        e = err if mask is None else err[mask]
        return float(np.sqrt(np.mean(e**2))) if e.size else None

    return {
        "samples": int(err.shape[0]),
        "n": int(err.size),
        "rmse_m": rmse(),
        "rmse_close_m": rmse(close),
        "rmse_far_m": rmse(~close),
        "max_abs_error_m": float(np.abs(err).max()) if err.size else None,
        "sign_errors": sign_errors,
        "sign_error_rate": sign_errors / err.size if err.size else None,
    }


# --------------------------------------------------------------------------- models
def _model_paths(models: Sequence[Path]) -> tuple[Path, ...]:
    if models:
        return tuple(models)
    from rndf.bundled import bundled_model_dir

    return tuple(sorted(bundled_model_dir().glob("*.safetensors")))


def bench_models(settings: Settings, samples: dict[str, Any], record: Callable[[str], None]) -> dict:
    """In-process timings (eager and fast, values and values + dd/dq), accuracy and the
    fast path's agreement with the eager one, for every model and device."""
    import torch

    from rndf.checkpoint import load_checkpoint
    from rndf.fast import EagerEvaluator, FastRNDF, fast_evaluator
    from rndf.networks import distance_and_jacobian

    timing, acc, agreement, models = [], [], [], []
    n_samples = samples["q"].shape[0]
    for path in settings.models:
        for device_name in settings.devices:
            device = torch.device(device_name)
            checkpoint = load_checkpoint(path, device=device)
            net = checkpoint.network
            config = checkpoint.config
            name = (
                f"{checkpoint.model_id} ({config.arch}, K={config.k})"
                if config.arch == "rndf"
                else f"{checkpoint.model_id} ({config.arch})"
            )
            if device_name == settings.devices[0]:
                models.append(
                    {
                        "model_id": checkpoint.model_id,
                        "path": str(path),
                        "arch": config.arch,
                        "k": config.k,
                        "n_joints": config.n_joints,
                        "n_links": config.n_links,
                    }
                )
            q_all = torch.from_numpy(samples["q"]).to(device)
            p_all = torch.from_numpy(samples["p"]).to(device)
            if q_all.shape[1] != config.n_joints or samples["sdf"].shape[1] != config.n_links:
                raise SystemExit(
                    f"{path}: the model takes {config.n_joints} joints and gives "
                    f"{config.n_links} links; the data set has {q_all.shape[1]} and "
                    f"{samples['sdf'].shape[1]}"
                )
            fast = fast_evaluator(net, workers=settings.fast_workers)
            eager_chunked = EagerEvaluator(net)
            sync = torch.cuda.synchronize if device.type == "cuda" else None

            def eager_values(q, p, net=net):
                with torch.inference_mode():
                    return net(q, p)

            methods = {
                ("eager", "values"): eager_values,  # the whole batch in one call
                ("fast", "values"): fast.distance,
                ("eager", "values+jacobian"): eager_chunked.distance_and_jacobian,
                ("fast", "values+jacobian"): fast.distance_and_jacobian,
            }
            # Per batch size, eager values, fast values and fast values + dd/dq are timed
            # side by side (alternating runs of calls), so that the ratios of the targets
            # share the machine's state; the slow eager Jacobian is timed on its own.
            groups = [
                [("eager", "values"), ("fast", "values"), ("fast", "values+jacobian")],
                [("eager", "values+jacobian")],
            ]
            if getattr(fast, "uses_amx", False):  # and what AMX gains, in the same runs
                fast_fp32 = FastRNDF(net, workers=settings.fast_workers, amx=False)
                methods[("fast-fp32", "values")] = fast_fp32.distance
                groups[0].insert(2, ("fast-fp32", "values"))
            rows: dict[tuple[str, str, int], dict] = {}
            for batch in settings.batches:
                if batch > n_samples:
                    continue
                q, p = q_all[:batch], p_all[:batch]
                for group in groups:
                    plans = {}
                    for method, output in group:
                        # the eager methods are slow: fewer repetitions at large batches
                        slow = batch * (30 if method == "eager" else 1) >= 2e5
                        plans[(method, output)] = (
                            lambda fn=methods[(method, output)], q=q, p=p: fn(q, p),
                            settings.min_time_s / 4 if slow else settings.min_time_s,
                            1 if batch >= 16384 and method == "eager" else 3,
                        )
                    for (method, output), t in _measure_side_by_side(plans, sync=sync).items():
                        rows[(method, output, batch)] = {
                            "model": name,
                            "model_id": checkpoint.model_id,
                            "arch": config.arch,
                            "k": config.k,
                            "device": device_name,
                            "method": method,
                            "output": output,
                            "batch": batch,
                            "us_per_sample": t["median_s"] / batch * 1e6,
                            "us_per_sample_best": t["min_s"] / batch * 1e6,
                            "samples_per_s": batch / t["median_s"],
                            "reps": t["reps"],
                        }
            for (method, output), _ in methods.items():  # the table's order
                for batch in settings.batches:
                    if (method, output, batch) in rows:
                        timing.append(rows[(method, output, batch)])
                        record(
                            f"{name} {device_name} {method} {output} batch {batch}: "
                            f"{timing[-1]['us_per_sample']:.3f} us/sample"
                        )
            # accuracy against the exact labels, and fast against eager, on every sample
            with torch.inference_mode():
                d_eager = (
                    torch.cat(
                        [net(q_all[i : i + 8192], p_all[i : i + 8192]) for i in range(0, n_samples, 8192)]
                    )
                    .cpu()
                    .numpy()
                )
            d_fast = fast.distance(q_all, p_all).cpu().numpy()
            for method, d in (("eager", d_eager), ("fast", d_fast)):
                acc.append(
                    {
                        "method": f"RNDF {method}",
                        "model": name,
                        "device": device_name,
                        **accuracy(d, samples["sdf"]),
                    }
                )
            n_jac = min(n_samples, 2048)
            qj, pj = q_all[:n_jac], p_all[:n_jac]
            with torch.no_grad():
                ref = distance_and_jacobian(net, qj, pj, wrt_q=True, wrt_p=True)
                net64 = load_checkpoint(path, device=device, dtype=torch.float64).network
                exact = distance_and_jacobian(net64, qj.double(), pj.double(), wrt_q=True, wrt_p=True)
            got = fast.distance_and_jacobian(qj, pj, wrt_q=True, wrt_p=True)
            agreement.append(
                {
                    "model": name,
                    "device": device_name,
                    "fast_path": type(fast).__name__,
                    "values_kernel": getattr(fast, "values_kernel", "torch"),
                    "uses_amx": bool(getattr(fast, "uses_amx", False)),
                    "workers": getattr(fast, "workers", 1),
                    "values_max_abs_diff_m": float(np.abs(d_fast - d_eager).max()),
                    # max over samples of |J_fast - J_autograd| / |J_autograd|, norms over all
                    # links and inputs of a sample (the acceptance criterion)
                    "dd_dq_max_rel_diff": _relative(got.dd_dq, ref.dd_dq),
                    "dd_dp_max_rel_diff": _relative(got.dd_dp, ref.dd_dp),
                    # the same per (sample, link): dominated by links whose dd/dq is nearly
                    # zero (the base link's is exactly zero), where float32 rounding is all
                    # there is; float32 autograd against float64 shows that floor
                    "dd_dq_max_rel_diff_per_link": _relative(got.dd_dq, ref.dd_dq, per_link=True),
                    "autograd_fp32_vs_fp64_dd_dq_max_rel_diff_per_link": _relative(
                        ref.dd_dq.double(), exact.dd_dq, per_link=True
                    ),
                    "fast_vs_fp64_dd_dq_max_rel_diff": _relative(got.dd_dq.double(), exact.dd_dq),
                    "jacobian_samples": n_jac,
                }
            )
    return {"timing": timing, "accuracy": acc, "agreement": agreement, "models": models}


def _relative(got, want, per_link: bool = False) -> float:
    """max over samples (or over (sample, link) pairs) of |got - want| / |want|."""
    if got.shape[0] == 0:
        return 0.0
    if per_link:
        diff, norm = (got - want).norm(dim=-1), want.norm(dim=-1)
    else:
        diff, norm = (got - want).flatten(1).norm(dim=1), want.flatten(1).norm(dim=1)
    return float((diff / norm.clamp_min(1e-12)).max())


# --------------------------------------------------------------------------- exact methods
def _link_geometry(robot) -> list[dict[str, Any]]:
    import trimesh

    links = []
    for mesh in robot.meshes:
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        hull = tm.convex_hull
        links.append(
            {
                "V": np.ascontiguousarray(mesh.vertices, np.float64),
                "F": np.ascontiguousarray(mesh.faces, np.int64),
                "HV": np.ascontiguousarray(hull.vertices, np.float64),
                "HF": np.ascontiguousarray(hull.faces, np.int64),
            }
        )
    return links


def _fcl_queries(links: list[dict]) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    """python-fcl: per link, a BVH of the mesh and the convex hull (GJK). A point is a
    sphere of radius 1e-9 m moved into each link's frame; signed distance is enabled (the
    hull gives negative penetration inside, the BVH never does: FACTS.md 5)."""
    import fcl

    request = fcl.DistanceRequest(enable_nearest_points=False, enable_signed_distance=True)
    point = fcl.CollisionObject(fcl.Sphere(1e-9), fcl.Transform())
    out = {}
    for kind in ("hull", "mesh"):
        objects = []
        for g in links:
            if kind == "mesh":
                model = fcl.BVHModel()
                model.beginModel(len(g["V"]), len(g["F"]))
                model.addSubModel(g["V"], g["F"])
                model.endModel()
            else:
                faces = np.hstack([np.full((len(g["HF"]), 1), 3), g["HF"]]).ravel()
                model = fcl.Convex(g["HV"], len(g["HF"]), faces)
            objects.append(fcl.CollisionObject(model, fcl.Transform()))

        def query(p_link: np.ndarray, objects=objects) -> np.ndarray:  # (n, L, 3) -> (n, L)
            d = np.empty(p_link.shape[:2])
            for i in range(p_link.shape[0]):
                for j, obj in enumerate(objects):
                    point.setTranslation(p_link[i, j])
                    d[i, j] = fcl.distance(point, obj, request, fcl.DistanceResult())
            return d

        out[kind] = query
    return out


def _coal_queries(links: list[dict]) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    import coal

    request, result = coal.DistanceRequest(), coal.DistanceResult()
    sphere, identity, pose = coal.Sphere(1e-9), coal.Transform3s(), coal.Transform3s()
    out = {}
    for kind in ("hull", "mesh"):
        shapes = []
        for g in links:
            if kind == "mesh":
                model = coal.BVHModelOBBRSS()
                model.beginModel(len(g["F"]), len(g["V"]))
                model.addVertices(g["V"])
                model.addTriangles(g["F"])
                model.endModel()
            else:
                verts = coal.StdVec_Vec3s()
                verts.extend(list(g["HV"]))
                tris = coal.StdVec_Triangle()
                tris.extend([coal.Triangle(int(a), int(b), int(c)) for a, b, c in g["HF"]])
                model = coal.Convex(verts, tris)
            shapes.append(model)

        def query(p_link: np.ndarray, shapes=shapes) -> np.ndarray:
            d = np.empty(p_link.shape[:2])
            for i in range(p_link.shape[0]):
                for j, shape in enumerate(shapes):
                    pose.setTranslation(p_link[i, j])
                    result.clear()
                    d[i, j] = coal.distance(sphere, pose, shape, identity, request, result)
            return d

        out[kind] = query
    return out


def bench_exact(settings: Settings, samples: dict[str, Any], record: Callable[[str], None]) -> dict:
    """Per-sample exact distances over all links in a Python loop (python-fcl, coal)."""
    import torch

    from rndf.robot import RobotDescription

    manifest = samples["dataset"].manifest["robot"]
    try:
        robot = RobotDescription.load(manifest["spec"], geometry=manifest.get("geometry"))
    except Exception as exc:  # a URDF path without its package map, moved files, ...
        return {"skipped": f"cannot load the data set's robot {manifest.get('spec')!r}: {exc}", "methods": []}
    if robot.urdf_sha256 != manifest.get("urdf_sha256"):
        logger.warning("the robot loaded for the exact methods differs from the data set's URDF")
    links = _link_geometry(robot)
    n = min(settings.exact_samples, samples["q"].shape[0])
    q = samples["q"][:n].astype(np.float64)
    p = samples["p"][:n].astype(np.float64)

    def link_frame_points() -> np.ndarray:  # (n, L, 3): p in every link's frame, from FK
        T = robot.forward_kinematics(torch.from_numpy(q)).numpy()  # (n, L, 4, 4)
        offset = p[:, None, :] - T[..., :3, 3]
        return np.einsum("nlji,nlj->nli", T[..., :3, :3], offset)

    t = _measure(link_frame_points, min_time=0.0, min_reps=3)
    fk_us = t["median_s"] / n * 1e6
    p_link = link_frame_points()
    backends: dict[str, Callable] = {}
    notes = []
    try:
        backends.update({f"python-fcl {k}": v for k, v in _fcl_queries(links).items()})
    except ImportError:
        notes.append("python-fcl is not installed (pip install 'rndf[bench]')")
    try:
        backends.update({f"coal {k}": v for k, v in _coal_queries(links).items()})
    except ImportError:
        notes.append("coal is not installed (pip install coal)")
    label = {"hull": "convex hull, GJK", "mesh": "mesh, BVH"}
    methods = []
    for key, query in backends.items():
        library, kind = key.rsplit(" ", 1)
        started = time.perf_counter()
        d = query(p_link)
        seconds = time.perf_counter() - started
        row = {
            "method": f"{library} ({label[kind]})",
            "library": library,
            "geometry": kind,
            "samples": n,
            "links": len(links),
            "loop_us_per_sample": seconds / n * 1e6,
            "fk_us_per_sample": fk_us,
            "us_per_sample": seconds / n * 1e6 + fk_us,
            **accuracy(d, samples["sdf"][:n]),
        }
        if kind == "mesh":
            row["rmse_unsigned_m"] = float(np.sqrt(np.mean((np.abs(d) - np.abs(samples["sdf"][:n])) ** 2)))
        methods.append(row)
        record(
            f"{row['method']}: {row['us_per_sample']:.1f} us/sample, "
            f"RMSE {row['rmse_m'] * 1e3:.2f} mm, {row['sign_errors']} sign errors"
        )
    return {"methods": methods, "notes": notes, "fk_us_per_sample": fk_us}


# --------------------------------------------------------------------------- gRPC
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
        port = _free_port()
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
    import torch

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
    metrics_port = _free_port()  # the server's own time per call, beside the client's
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
            rows = []
            for jac in (False, True):
                for size in sizes:
                    q, p = samples["q"][:size], samples["p"][:size]
                    q_t, p_t = torch.from_numpy(q), torch.from_numpy(p)
                    # the same batch in this process, in alternating runs: the share of
                    # in-process speed that the service keeps, at one state of the machine
                    in_process = fast.distance_and_jacobian if jac else fast.distance
                    times = _measure_side_by_side(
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
            # cloud: 1 configuration x 1,000 points (latency), and 16 x 1,024 (throughput)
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
            rows.append(
                {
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
            )
            n_points = min(1024, n_samples)
            q16, p_cloud = samples["q"][:16], samples["p"][:n_points]
            t = _measure(
                lambda q16=q16, p_cloud=p_cloud, model_id=model_id: client.distance(
                    q16, p_cloud, mode="cloud", model_id=model_id
                ),
                min_time=settings.min_time_s,
                min_reps=3,
            )
            rows.append(
                {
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
            )
            # the server's answers against the fast path in process
            size = min(16384, n_samples)
            got = client.distance(samples["q"][:size], samples["p"][:size], mode="paired", model_id=model_id)
            want = fast.distance(torch.from_numpy(samples["q"][:size]), torch.from_numpy(samples["p"][:size]))
            results.setdefault("max_abs_diff_vs_in_process_m", {})[model_id] = float(
                np.abs(got.d - want.numpy()).max()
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


# --------------------------------------------------------------------------- targets
def _timing(results: dict, **where: Any) -> dict | None:
    for row in results.get("models", {}).get("timing", []):
        if all(row.get(k) == v for k, v in where.items()):
            return row
    return None


def evaluate_targets(results: dict) -> list[dict[str, Any]]:
    """The issue's targets, each with its measured value (None when not measured)."""
    targets = []

    def add(name: str, value: float | None, target: str, passed: bool | None) -> None:
        targets.append({"target": name, "value": value, "goal": target, "passed": passed})

    models = results.get("models", {})
    k64 = [m for m in models.get("models", []) if m["arch"] == "rndf" and m["k"] == 64]
    model_ids = [m["model_id"] for m in (k64 or [m for m in models.get("models", []) if m["arch"] == "rndf"])]
    batches = sorted({r["batch"] for r in models.get("timing", [])})
    big = [b for b in batches if b >= 16384]
    exact = {
        m["geometry"]: m for m in results.get("exact", {}).get("methods", []) if m["library"] == "python-fcl"
    }
    for model_id in model_ids[:1]:
        for b in big:
            fast = _timing(results, model_id=model_id, device="cpu", method="fast", output="values", batch=b)
            eager = _timing(
                results, model_id=model_id, device="cpu", method="eager", output="values", batch=b
            )
            if fast and eager:
                ratio = fast["samples_per_s"] / eager["samples_per_s"]
                add(f"{model_id} values, batch {b}: fast / eager samples/s", ratio, ">= 2.5", ratio >= 2.5)
                add(
                    f"{model_id} values, batch {b}: fast us/sample",
                    fast["us_per_sample"],
                    "<= 2.0 (aim)",
                    fast["us_per_sample"] <= 2.0,
                )
            jac = _timing(
                results, model_id=model_id, device="cpu", method="fast", output="values+jacobian", batch=b
            )
            if fast and jac:
                ratio = jac["us_per_sample"] / fast["us_per_sample"]
                add(f"{model_id} batch {b}: values+dd/dq time / values time", ratio, "<= 3", ratio <= 3)
            if fast and "mesh" in exact:
                ratio = exact["mesh"]["us_per_sample"] / fast["us_per_sample"]
                add(
                    f"{model_id} batch {b}: python-fcl mesh (8 links) / fast, per sample",
                    ratio,
                    ">= 50",
                    ratio >= 50,
                )
        grpc = results.get("grpc", {})
        for row in grpc.get("requests", []):
            if row["model_id"] != model_id:
                continue
            if row["mode"] == "paired" and row["samples"] == 16384 and not row["jacobian"]:
                # against the same batch in process, timed beside it (older results: the
                # in-process table's figure)
                table = _timing(
                    results, model_id=model_id, device="cpu", method="fast", output="values", batch=16384
                )
                inproc = row.get("in_process_samples_per_s") or (table or {}).get("samples_per_s")
                if inproc:
                    share = row["samples_per_s"] / inproc
                    add(
                        f"{model_id} gRPC paired 16,384: share of in-process samples/s",
                        share,
                        ">= 0.70",
                        share >= 0.70,
                    )
            if row["mode"] == "cloud" and row["configs"] == 1 and row["points"] == 1000:
                add(
                    f"{model_id} gRPC cloud 1 x 1,000: p50 latency (ms)",
                    row["latency_p50_ms"],
                    "<= 2 ms",
                    row["latency_p50_ms"] <= 2.0,
                )
    for a in models.get("agreement", []):
        add(
            f"{a['model']} {a['device']}: fast vs eager, max |d difference| (m)",
            a["values_max_abs_diff_m"],
            "<= 1e-5",
            a["values_max_abs_diff_m"] <= 1e-5,
        )
        add(
            f"{a['model']} {a['device']}: fast vs autograd, dd/dq relative to its norm",
            a["dd_dq_max_rel_diff"],
            "<= 1e-4",
            a["dd_dq_max_rel_diff"] <= 1e-4,
        )
    rss = results.get("grpc", {}).get("rss_mb", {}).get("VmRSS")
    if rss is not None:
        n = len(results.get("grpc", {}).get("models", []))
        add(f"server RSS with {n} models on CPU (MB)", rss, "< 600", rss < 600)
    gpu = [
        r
        for r in models.get("timing", [])
        if r["device"].startswith("cuda")
        and r["method"] == "fast"
        and r["output"] == "values"
        and r["batch"] == 100_000
        and r["k"] == 64
    ]
    for row in gpu:
        add(
            f"{row['model_id']} CUDA values, batch 100,000 (us/sample)",
            row["us_per_sample"],
            "< 0.183 (paper)",
            row["us_per_sample"] < 0.183,
        )
    return targets


# --------------------------------------------------------------------------- reports
def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    if abs(x) >= 100:
        return f"{x:.1f}"
    if 0 < abs(x) < 0.01:
        return f"{x:.2e}"
    return f"{x:.{digits}f}"


def write_markdown(results: dict, path: Path) -> None:
    meta = results["meta"]
    lines = [
        "# rndf-bench results",
        "",
        f"{meta['started']} on {meta['cpu']} ({meta['cpu_count']} CPUs, torch {meta['torch']}, "
        f"{meta['threads']} torch threads{', ' + meta['cuda'] if meta.get('cuda') else ''}); "
        f"load average at start {meta['load_average_start']}, at end {meta.get('load_average_end')}. "
        f"{meta['n_samples']:,} samples from `{meta['data']}`"
        f"{' (quick mode)' if meta['quick'] else ''}; times are medians.",
        "",
    ]
    timing = results.get("models", {}).get("timing", [])
    if timing:
        batches = sorted({r["batch"] for r in timing})
        lines += [
            "## RNDF in process: microseconds per (q, p) sample, all links",
            "",
            "eager values: the network called on the whole batch; eager values+jacobian: "
            "`distance_and_jacobian` in chunks of 2,048 (the server's eager path); fast: `rndf.fast`; "
            "fast-fp32 (where the fast values use AMX): the same kernel with its values on float32 FMAs "
            "(`RNDF_AMX=0`), timed beside it.",
            "",
            "| model | device | method | output | " + " | ".join(f"{b:,}" for b in batches) + " |",
            "|---" * (4 + len(batches)) + "|",
        ]
        keys = []
        for r in timing:
            key = (r["model"], r["device"], r["method"], r["output"])
            if key not in keys:
                keys.append(key)
        for key in keys:
            cells = []
            for b in batches:
                row = next(
                    (
                        r
                        for r in timing
                        if (r["model"], r["device"], r["method"], r["output"]) == key and r["batch"] == b
                    ),
                    None,
                )
                cells.append(_fmt(row["us_per_sample"]) if row else "-")
            lines.append("| " + " | ".join(key) + " | " + " | ".join(cells) + " |")
        lines.append("")
    agreement = results.get("models", {}).get("agreement", [])
    if agreement:
        lines += [
            "## Fast path against the eager model",
            "",
            "Jacobian differences relative to autograd's, max over samples with norms over all links "
            "and inputs of a sample (per link: over (sample, link) pairs, where near-zero link "
            "Jacobians make float32 rounding visible; float32 autograd against float64 for scale).",
            "",
            "| model | device | evaluator | max abs diff of d (m) | dd/dq rel diff | dd/dp rel diff "
            "| dd/dq per link | autograd fp32 vs fp64 per link |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for a in agreement:
            lines.append(
                f"| {a['model']} | {a['device']} | {a['fast_path']} "
                f"(kernel: {a.get('values_kernel', 'torch')}{', AMX' if a.get('uses_amx') else ''}, "
                f"{a.get('workers', 1)} workers) | "
                f"{a['values_max_abs_diff_m']:.2e} | {a['dd_dq_max_rel_diff']:.2e} | "
                f"{a['dd_dp_max_rel_diff']:.2e} | {a['dd_dq_max_rel_diff_per_link']:.2e} | "
                f"{a['autograd_fp32_vs_fp64_dd_dq_max_rel_diff_per_link']:.2e} |"
            )
        lines.append("")
    acc = list(results.get("models", {}).get("accuracy", []))
    exact = results.get("exact", {}).get("methods", [])
    if acc or exact:
        lines += [
            "## Accuracy against the exact labels",
            "",
            "| method | model / geometry | samples | us/sample | RMSE (mm) | close RMSE (mm) | far RMSE (mm) "
            "| max error (mm) | sign errors |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for a in acc:
            big = max(
                (r["batch"] for r in timing if r["model"] == a["model"] and r["device"] == a["device"]),
                default=None,
            )
            method = a["method"].split()[-1]
            t = next(
                (
                    r
                    for r in timing
                    if r["model"] == a["model"]
                    and r["device"] == a["device"]
                    and r["method"] == method
                    and r["output"] == "values"
                    and r["batch"] == big
                ),
                None,
            )
            lines.append(
                _acc_row(f"{a['method']} ({a['device']})", a["model"], a, t["us_per_sample"] if t else None)
            )
        for e in exact:
            lines.append(_acc_row(e["method"], f"all {e['links']} links, exact", e, e["us_per_sample"]))
        lines.append("")
        if exact:
            lines += [
                "Exact methods: one point (a sphere of radius 1e-9 m) against each link in a Python loop, "
                "batched forward kinematics included; a BVH mesh distance is never negative inside "
                "(its sign errors are the inside points), the convex hull overstates the link.",
                "",
            ]
    grpc = results.get("grpc", {})
    if grpc.get("requests"):
        lines += [
            "## Through gRPC on loopback (one request at a time)",
            "",
            f"`rndf-server --device cpu` with the server's defaults"
            f"{' and ' + ' '.join(grpc.get('server_args', [])) if grpc.get('server_args') else ''}; "
            "the client is `rndf_client.DistanceClient` in the benchmark's process. Paired requests "
            "alternate (in runs, as in process) with the same batch through `rndf.fast` in the "
            "benchmark's process: the last column is the service's share of that speed.",
            "",
            "| model | mode | configs x points | jacobian | p50 latency (ms) | us/sample | samples/s "
            "| share of in-process |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in grpc["requests"]:
            inproc = r.get("in_process_samples_per_s")
            share = r["samples_per_s"] / inproc if inproc else None
            lines.append(
                f"| {r['model_id']} | {r['mode']} | {r['configs']} x {r['points']:,} | "
                f"{'yes' if r['jacobian'] else 'no'} | {_fmt(r['latency_p50_ms'])} | "
                f"{_fmt(r['us_per_sample'])} | {_fmt(r['samples_per_s'])} | "
                f"{'' if share is None else f'{share:.0%}'} |"
            )
        for r in grpc["requests"]:
            if r.get("server_handler_mean_ms") is not None:
                lines += [
                    "",
                    f"{r['model_id']} cloud {r['configs']} x {r['points']:,}: the server's handler "
                    f"(`rndf_request_seconds`, mean over the {r['requests']} calls) took "
                    f"{_fmt(r['server_handler_mean_ms'])} ms of the client's p50 "
                    f"{_fmt(r['latency_p50_ms'])} ms; the rest is gRPC transport and the client.",
                ]
        rss = grpc.get("rss_mb", {})
        lines += [
            "",
            f"Server RSS: {_fmt(rss.get('VmRSS'), 1)} MB (peak {_fmt(rss.get('VmHWM'), 1)} MB) with "
            f"{len(grpc.get('models', []))} models; after start "
            f"{_fmt(grpc.get('rss_after_start_mb', {}).get('VmRSS'), 1)} MB.",
            "",
        ]
    elif grpc.get("skipped"):
        lines += [f"gRPC: skipped ({grpc['skipped']}).", ""]
    if results.get("targets"):
        lines += ["## Targets", "", "| target | measured | goal | met |", "|---|---|---|---|"]
        for t in results["targets"]:
            lines.append(
                f"| {t['target']} | {_fmt(t['value'])} | {t['goal']} | "
                f"{'-' if t['passed'] is None else ('yes' if t['passed'] else 'no')} |"
            )
        lines.append("")
    for note in results.get("notes", []):
        lines.append(f"- {note}")
    path.write_text("\n".join(lines) + "\n")


def _acc_row(method: str, model: str, a: dict, us: float | None) -> str:
    mm = lambda x: "-" if x is None else f"{x * 1e3:.2f}"  # noqa: E731
    return (
        f"| {method} | {model} | {a['samples']:,} | {_fmt(us)} | {mm(a['rmse_m'])} | "
        f"{mm(a['rmse_close_m'])} | {mm(a['rmse_far_m'])} | {mm(a['max_abs_error_m'])} | "
        f"{a['sign_errors']:,} ({a['sign_error_rate'] * 100:.2f} %) |"
    )


def write_plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    timing = results.get("models", {}).get("timing", [])
    fig, ax = plt.subplots(figsize=(9, 6))
    keys = []
    for r in timing:
        key = (r["model"], r["device"], r["method"], r["output"])
        if key not in keys:
            keys.append(key)
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    groups = list(dict.fromkeys((k[0], k[1]) for k in keys))  # one colour per model and device
    for key in keys:
        rows = sorted(
            (r for r in timing if (r["model"], r["device"], r["method"], r["output"]) == key),
            key=lambda r: r["batch"],
        )
        ax.plot(
            [r["batch"] for r in rows],
            [r["us_per_sample"] for r in rows],
            {"fast": "-", "fast-fp32": ":"}.get(key[2], "--"),
            marker="o" if key[3] == "values" else "s",
            color=palette[groups.index((key[0], key[1])) % len(palette)],
            label=f"{key[0]} {key[1]} {key[2]} {key[3]}",
        )
    greys = iter(["0.15", "0.35", "0.55", "0.7", "0.8", "0.9"])
    for e in results.get("exact", {}).get("methods", []):
        ax.axhline(
            e["us_per_sample"],
            linestyle=":" if e["geometry"] == "mesh" else "-.",
            color=next(greys, "0.5"),
            label=f"{e['method']} ({e['links']} links, exact)",
        )
    for (name, us), marker in zip(PAPER.items(), ("x", "+", "*"), strict=True):
        ax.plot([100_000], [us], marker, color="red", markersize=10, label=name)
    for r in results.get("grpc", {}).get("requests", []):
        if r["mode"] == "paired" and not r["jacobian"]:
            ax.plot([r["samples"]], [r["us_per_sample"]], "^", color="black", markersize=6)
    ax.plot([], [], "^", color="black", label="through gRPC, paired values")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch size (samples per call)")
    ax.set_ylabel("time per (q, p) sample, all links (us)")
    ax.set_title("RNDF against exact distance")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- driver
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
        "load_average_start": _load_average(),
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
    meta["load_average_end"] = _load_average()
    meta["seconds"] = time.perf_counter() - started
    results["targets"] = evaluate_targets(results)
    (settings.out / "results.json").write_text(json.dumps(results, indent=2, default=_json_default) + "\n")
    write_markdown(results, settings.out / "results.md")
    write_plot(results, settings.out / "time_per_sample.png")
    return results


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rndf-bench", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--data",
        type=Path,
        default=Path("data/iiwa-test"),
        help="held-out data set directory with exact labels (default: data/iiwa-test)",
    )
    parser.add_argument(
        "--models",
        type=Path,
        nargs="*",
        default=None,
        help="checkpoints (.safetensors); default: the bundled rndf/models/*.safetensors",
    )
    parser.add_argument("--out", type=Path, default=Path("bench-results"), help="output directory")
    parser.add_argument(
        "--quick", action="store_true", help="a run of under a minute (fewer sizes and samples)"
    )
    parser.add_argument(
        "--batches",
        type=str,
        default=None,
        help=f"comma-separated batch sizes (default {','.join(map(str, FULL_BATCHES))}; "
        f"quick {','.join(map(str, QUICK_BATCHES))})",
    )
    parser.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="auto: CPU, and CUDA as well when present",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch threads, in process and in the server (default: torch's default)",
    )
    parser.add_argument(
        "--exact-samples",
        type=int,
        default=None,
        help="samples for the exact methods' Python loops (default 2000; quick 300)",
    )
    parser.add_argument(
        "--min-time", type=float, default=None, help="seconds per timing (default 0.5; quick 0.1)"
    )
    parser.add_argument(
        "--latency-requests",
        type=int,
        default=None,
        help="requests for the gRPC latency percentiles (default 300; quick 50)",
    )
    parser.add_argument("--no-grpc", action="store_true", help="skip the gRPC measurements")
    parser.add_argument(
        "--server-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra rndf-server argument, repeatable (e.g. --server-arg=--max-delay-us=0)",
    )
    parser.add_argument(
        "--fast-workers",
        type=int,
        default=0,
        help="worker threads of the fast path, in process and in the server (0 = torch threads; "
        "1 = one chunk at a time on torch's intra-op threads)",
    )
    parser.add_argument("--no-exact", action="store_true", help="skip python-fcl and coal")
    parser.add_argument("--seed", type=int, default=0, help="seed of the shared sample draw")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    import torch

    from rndf_training.dataset import DatasetError

    models = _model_paths(args.models or ())
    if not models:
        print("rndf-bench: no models: pass --models, or bundle checkpoints in rndf/models/", file=sys.stderr)
        return 2
    missing = [m for m in models if not Path(m).is_file()]
    if missing:
        print(f"rndf-bench: model file(s) not found: {', '.join(map(str, missing))}", file=sys.stderr)
        return 2
    try:
        batches = (
            tuple(int(b) for b in args.batches.split(","))
            if args.batches
            else (QUICK_BATCHES if args.quick else FULL_BATCHES)
        )
    except ValueError:
        print(
            f"rndf-bench: --batches must be comma-separated integers, got {args.batches!r}", file=sys.stderr
        )
        return 2
    if not batches or min(batches) < 1:
        print("rndf-bench: batch sizes must be >= 1", file=sys.stderr)
        return 2
    devices = (
        ("cpu",)
        if args.device == "cpu"
        else ("cuda",)
        if args.device == "cuda"
        else (("cpu", "cuda") if torch.cuda.is_available() else ("cpu",))
    )
    if "cuda" in devices and not torch.cuda.is_available():
        print("rndf-bench: --device cuda, but torch sees no CUDA device", file=sys.stderr)
        return 2
    quick = args.quick
    settings = Settings(
        data=args.data,
        models=tuple(Path(m) for m in models),
        out=args.out,
        quick=quick,
        batches=tuple(sorted(set(batches))),
        devices=devices,
        threads=args.threads,
        exact_samples=args.exact_samples or (300 if quick else 2000),
        min_time_s=args.min_time if args.min_time is not None else (0.1 if quick else 0.5),
        grpc=not args.no_grpc,
        exact=not args.no_exact,
        seed=args.seed,
        latency_requests=args.latency_requests or (50 if quick else 300),
        server_args=tuple(args.server_arg),
        fast_workers=args.fast_workers,
    )

    def record(line: str) -> None:
        print(line, flush=True)

    try:
        results = run_benchmark(settings, record)
    except DatasetError as exc:
        print(f"rndf-bench: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {settings.out / 'results.md'}, results.json, time_per_sample.png "
        f"in {results['meta']['seconds']:.1f} s"
    )
    for t in results["targets"]:
        met = "-" if t["passed"] is None else ("met" if t["passed"] else "NOT met")
        print(f"  {t['target']}: {_fmt(t['value'])} (goal {t['goal']}): {met}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
