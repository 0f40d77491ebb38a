#!/usr/bin/env python
"""Service figures: rndf-loadtest against a real server beside the same work in-process.

    python scripts/measure_service.py [--model-dir DIR] [--model ID] [--duration 10]

Starts ``rndf-server`` as a subprocess on a free loopback port, measures with
``rndf-loadtest`` (another subprocess, so client and server do not share a GIL):

- latency: 1 configuration x 1,000 points (cloud), one client, p50 / p99;
- throughput: requests of 16,384 paired samples, two clients, samples/s;

and, before starting the server, times the same shapes in this process with the eager
network and the same torch threads.
Prints a markdown table and writes JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from rndf.ports import free_port

BIN = Path(sys.executable).parent


def _wait_serving(address: str, timeout: float = 60.0) -> None:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    deadline = time.monotonic() + timeout
    with grpc.insecure_channel(address) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.monotonic() < deadline:
            try:
                reply = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=1.0)
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.2)
    raise RuntimeError(f"server at {address} did not become SERVING within {timeout} s")


def _loadtest(address: str, model: str, args: list[str]) -> dict:
    cmd = [str(BIN / "rndf-loadtest"), "--address", address, "--json", "-", "--no-progress", *args]
    if model:
        cmd += ["--model", model]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out[out.index("{"):])


def _median_seconds(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def in_process(model_dir: str, model_id: str, threads: int, repeats: int) -> dict:
    import numpy as np
    import torch

    from rndf.checkpoint import load_checkpoint

    torch.set_num_threads(threads)
    paths = sorted(Path(model_dir).glob("*.safetensors"))
    checkpoints = [load_checkpoint(p) for p in paths]
    ckpt = next((c for c in checkpoints if c.model_id == model_id), checkpoints[0])
    net = ckpt.network
    m = len(ckpt.robot.joint_names)
    rng = np.random.default_rng(0)
    q1 = torch.from_numpy(rng.uniform(-1, 1, (1, m)).astype(np.float32))
    cloud = torch.from_numpy(rng.uniform(-1, 1, (1000, 3)).astype(np.float32))
    qp = torch.from_numpy(rng.uniform(-1, 1, (16384, m)).astype(np.float32))
    pp = torch.from_numpy(rng.uniform(-1, 1, (16384, 3)).astype(np.float32))
    with torch.inference_mode():
        t_cloud = _median_seconds(lambda: net(q1.expand(1000, m), cloud), repeats)
        t_paired = _median_seconds(lambda: net(qp, pp), repeats)
    return {"model_id": ckpt.model_id, "cloud_1x1000_ms": 1e3 * t_cloud,
            "paired_16384_samples_per_s": 16384 / t_paired, "threads": threads}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model-dir", default=None, help="default: the bundled models")
    parser.add_argument("--model", default="", help="model id (default: the server's default)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per load test")
    parser.add_argument("--threads", type=int, default=2, help="torch threads, server and in-process")
    parser.add_argument("--json", default=None, help="write the figures here too")
    args = parser.parse_args(argv)
    if args.model_dir is None:
        from rndf_server.config import bundled_model_dir

        args.model_dir = str(bundled_model_dir())

    # In-process first, while nothing else runs in this process or beside it.
    local = in_process(args.model_dir, args.model, args.threads, repeats=50)
    address = f"127.0.0.1:{free_port()}"
    server = subprocess.Popen([str(BIN / "rndf-server"), "--address", address, "--model-dir",
                               args.model_dir, "--torch-threads", str(args.threads)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_serving(address)
        d = str(args.duration)
        latency = _loadtest(address, args.model, ["--concurrency", "1", "--duration", d, "--warmup", "1",
                                                  "--configs", "1", "--points", "1000", "--mode", "cloud"])
        throughput = _loadtest(address, args.model, ["--concurrency", "2", "--duration", d, "--warmup",
                                                     "1", "--configs", "16384", "--mode", "paired"])
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=30)
    figures = {"loadtest_cloud_1x1000": latency, "loadtest_paired_16384": throughput,
               "in_process": local, "cpu_count": os.cpu_count()}

    lat = latency["latency_ms"]
    served = throughput["samples_per_s"]
    print(f"# Service figures ({local['model_id']}, torch threads {args.threads}, "
          f"{os.cpu_count()} cores)\n")
    print("| measurement | through gRPC (rndf-loadtest) | in-process (eager network) | ratio |")
    print("|---|---|---|---|")
    print(f"| 1 config x 1,000 points, latency p50 / p99 | {lat['p50']:.2f} / {lat['p99']:.2f} ms "
          f"| {local['cloud_1x1000_ms']:.2f} ms (median) | |")
    print(f"| 16,384 paired samples per request, samples/s | {served:,.0f} "
          f"| {local['paired_16384_samples_per_s']:,.0f} "
          f"| {served / local['paired_16384_samples_per_s']:.2f} |")
    errors = {**latency.get("errors", {}), **throughput.get("errors", {})}
    print(f"\nerrors: {errors or 'none'}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
