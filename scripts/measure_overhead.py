#!/usr/bin/env python
"""The service's per-request overhead beside the gRPC floor, measured in one run.

    python scripts/measure_overhead.py [--duration 8] [--rounds 1] [--scenarios all] [--json out.json]
        [--server-args '...'] [--also-server-args '--processes 2'] [--connections 16]

Starts two servers as subprocesses on this machine: the floor (a bare grpcio server whose
Distance handler does no work: it returns a prepared DistanceResponse of the size a real
answer to that request has) and ``rndf-server`` (default flags, metrics on a free port).
Then drives each with the same load generator (``rndf-loadtest``'s ``run_load``, one
shared ``DistanceClient``, closed loop) for each scenario:

    paired-1    1 client,  paired B=64          (p50 target: <= 1.3x the floor's)
    paired-16   16 clients, paired B=64         (req/s target: >= 50 % of the floor's)
    cloud-1     1 client,  cloud 1 x 1,000
    cloud-64    64 clients, cloud 1 x 1,000     (samples/s target: >= 70 % of in-process)

and prints, per scenario, req/s, samples/s, p50/p99 of both servers and their ratios,
with the ``rndf_batch_size`` histogram the server's batcher formed during it (the
difference of the metric before and after, warm-up included). The reference of the cloud-64
target, the in-process fast path (the served model's evaluator, loaded in this process and
called directly) at batch 16,384 on the same random draw, is timed before and after the
scenarios; the load average is printed at the start and the end.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from typing import Any

import grpc
import numpy as np

from rndf.ports import free_port
from rndf_client._client import DistanceClient
from rndf_client._gen.rndf.v1 import rndf_service_pb2, rndf_service_pb2_grpc
from rndf_client.loadtest_cli import LoadSpec, make_pool, run_load
from rndf_client.wire import encode

MODEL_ID = "iiwa-rndf-k64"
SCENARIOS = {  # name: (clients, mode, configs, points)
    "paired-1": (1, "paired", 64, 64),
    "paired-16": (16, "paired", 64, 64),
    "cloud-1": (1, "cloud", 1, 1000),
    "cloud-64": (64, "cloud", 1, 1000),
}
IN_PROCESS_BATCH = 16384


# ------------------------------------------------------------------ the floor server
def serve_floor(port: int, n_links: int, threads: int) -> None:
    """A bare grpcio server: Distance answers with zeros of the real answer's shape."""
    from concurrent.futures import ThreadPoolExecutor

    responses: dict[tuple, rndf_service_pb2.DistanceResponse] = {}

    class FloorServicer(rndf_service_pb2_grpc.RndfServiceServicer):
        def Distance(self, request, context):
            key = (tuple(request.q.shape), tuple(request.points.shape), request.point_mode)
            response = responses.get(key)
            if response is None:  # the first request of a shape: built once
                configs, points = request.q.shape[0], request.points.shape[0]
                cloud = request.point_mode == rndf_service_pb2.POINT_MODE_CLOUD
                shape = (configs, points, n_links) if cloud else (configs, n_links)
                response = responses.setdefault(key, rndf_service_pb2.DistanceResponse(
                    model_id=MODEL_ID, model_version="0", distance=encode(np.zeros(shape, np.float32))))
            return response

    server = grpc.server(ThreadPoolExecutor(max_workers=threads))
    rndf_service_pb2_grpc.add_RndfServiceServicer_to_server(FloorServicer(), server)
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    server.wait_for_termination()


# ------------------------------------------------------------------ measuring
def batch_histogram(metrics_port: int) -> dict[str, float]:
    """rndf_batch_size{model=MODEL_ID} cumulative bucket counts (le -> count)."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10).read().decode()
    buckets = {}
    for line in text.splitlines():
        if line.startswith("rndf_batch_size_bucket") and f'model="{MODEL_ID}"' in line:
            le = line.split('le="')[1].split('"')[0]
            buckets[le] = float(line.rsplit(" ", 1)[1])
    return buckets


def histogram_delta(before: dict[str, float], after: dict[str, float]) -> dict[str, int]:
    """Passes per bucket (non-cumulative) between two readings: 'le' -> passes."""
    out, previous = {}, 0.0
    for le in after:
        cumulative = after[le] - before.get(le, 0.0)
        if cumulative - previous:
            out[le] = int(cumulative - previous)
        previous = cumulative
    return out


def wait_ready(address: str, timeout_s: float = 120.0, connections: int = 1) -> None:
    """Until ``connections`` fresh connections each find the model (every worker of
    ``--processes N`` has loaded it, given enough connections)."""
    deadline = time.monotonic() + timeout_s
    ready = 0
    while ready < connections:
        try:
            own_connection = [("grpc.use_local_subchannel_pool", 1)]
            with DistanceClient(address, timeout=5, channel_options=own_connection) as client:
                client.get_model(MODEL_ID)
                ready += 1
        except Exception:
            if time.monotonic() > deadline:
                raise
            ready = 0
            time.sleep(0.5)
    time.sleep(0.5)  # the model loaded, the server marks itself ready just after


class ClientsOverConnections:
    """``connections`` DistanceClients, each on a TCP connection of its own (a channel with
    its own subchannel pool), the load generator's threads spread over them round-robin (a
    thread keeps its client): the calls reach every process of ``rndf-server --processes
    N``, which the kernel shares out by connection."""

    def __init__(self, address: str, connections: int) -> None:
        self._clients = [DistanceClient(address, timeout=10.0, model_id=MODEL_ID,
                                        channel_options=[("grpc.use_local_subchannel_pool", 1)])
                         for _ in range(connections)]
        self._mine = threading.local()
        self._next = itertools.count()

    def distance(self, *args: Any, **kwargs: Any) -> Any:
        client = getattr(self._mine, "client", None)
        if client is None:
            client = self._mine.client = self._clients[next(self._next) % len(self._clients)]
        return client.distance(*args, **kwargs)

    def __enter__(self) -> ClientsOverConnections:
        return self

    def __exit__(self, *exc: object) -> None:
        for client in self._clients:
            client.close()


def load(address: str, scenario: str, duration_s: float, warmup_s: float, limits: np.ndarray,
         connections: int = 1) -> dict:
    clients, mode, configs, points = SCENARIOS[scenario]
    spec = LoadSpec(concurrency=clients, duration_s=duration_s, requests=None, rate=None, warmup_s=warmup_s,
                    configs=configs, points=points, mode=mode, jacobian=False, timeout_s=10.0)
    if connections > 1:
        with ClientsOverConnections(address, min(connections, clients)) as spread:
            return run_load(spread, spec, make_pool(limits, spec, seed=0))  # type: ignore[arg-type]
    with DistanceClient(address, timeout=10.0, model_id=MODEL_ID) as client:
        return run_load(client, spec, make_pool(limits, spec, seed=0))


def in_process_evaluator(stack: contextlib.ExitStack) -> Callable[[np.ndarray, np.ndarray], Any]:
    """The served model's evaluator in this process (a server on a free port loads it as
    rndf-server does), values only."""
    import torch

    from rndf_server.app import run_server
    from rndf_server.compute import Kind
    from rndf_server.config import ServerConfig

    server = stack.enter_context(run_server(ServerConfig(address="127.0.0.1:0")))
    evaluate = server.servicer.models.batchers[MODEL_ID]._evaluate
    torch.set_num_threads(evaluate.caller_intra_op_threads)  # as the batcher's worker has them

    return lambda q, p: evaluate(Kind(), torch.from_numpy(q), torch.from_numpy(p))


def in_process_samples_per_s(evaluate: Callable, limits: np.ndarray, repeats: int) -> float:
    """``evaluate`` at IN_PROCESS_BATCH samples (paired, the load's random draw), best of ``repeats``."""
    spec = LoadSpec(1, 1.0, None, None, 0.0, IN_PROCESS_BATCH, 1, "paired", False, None)
    q, p = make_pool(limits, spec, seed=0, size=1)[0]
    evaluate(q, p)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        evaluate(q, p)
        best = min(best, time.perf_counter() - start)
    return IN_PROCESS_BATCH / best


def summary(report: dict) -> dict:
    lat = report["latency_ms"]
    return {"req_s": report["ok_requests_per_s"], "samples_s": report["samples_per_s"],
            "p50_ms": lat["p50"], "p99_ms": lat["p99"], "errors": report["errors"]}


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--serve-floor":
        serve_floor(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=8.0, help="seconds measured per run")
    parser.add_argument("--warmup", type=float, default=1.0, help="unmeasured seconds before each")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--server-args", default="", help="extra rndf-server flags (one string), "
                        "e.g. '--processes 2'")
    parser.add_argument("--connections", type=int, default=1,
                        help="TCP connections the load's threads are spread over (at most one per "
                        "thread), to both servers alike; 1: one shared client, as rndf-loadtest")
    parser.add_argument("--model-poll-s", default="0", help="rndf-server's --model-poll-s; 0 here, so "
                        "that a checkpoint rewritten during the run does not reload models mid-scenario")
    parser.add_argument("--rounds", type=int, default=1,
                        help="floor and server(s) measured alternately this many times per scenario "
                        "(--duration each); ratios also as their median over the rounds")
    parser.add_argument("--also-server-args", default=None,
                        help="start a second rndf-server ('rndf-b') with these extra flags, measured in "
                        "the same rounds, e.g. '--processes 2'")
    parser.add_argument("--json", help="also write the figures as JSON")
    args = parser.parse_args()

    floor_port, rndf_port, metrics_port = free_port(), free_port(), free_port()
    floor = subprocess.Popen([sys.executable, __file__, "--serve-floor", str(floor_port), "8", "64"])
    server = subprocess.Popen(
        [sys.executable, "-m", "rndf_server.main", "--address", f"127.0.0.1:{rndf_port}",
         "--metrics-port", str(metrics_port), "--metrics-host", "127.0.0.1", "--log-level", "WARNING",
         "--model-poll-s", args.model_poll_s, *args.server_args.split()])
    other = None
    if args.also_server_args is not None:
        other_port, other_metrics_port = free_port(), free_port()
        other = subprocess.Popen(
            [sys.executable, "-m", "rndf_server.main", "--address", f"127.0.0.1:{other_port}",
             "--metrics-port", str(other_metrics_port), "--metrics-host", "127.0.0.1",
             "--log-level", "WARNING", "--model-poll-s", args.model_poll_s, *args.server_args.split(),
             *args.also_server_args.split()])
    results: dict = {"load_average_start": os.getloadavg(), "scenarios": {}, "server_args": args.server_args,
                     "also_server_args": args.also_server_args, "connections": args.connections,
                     "rounds": args.rounds}
    stack = contextlib.ExitStack()
    try:
        evaluate = in_process_evaluator(stack)
        wait_ready(f"127.0.0.1:{rndf_port}", connections=max(args.connections, 1) * 2)
        if other is not None:
            wait_ready(f"127.0.0.1:{other_port}", connections=max(args.connections, 1) * 2)
        with DistanceClient(f"127.0.0.1:{rndf_port}", timeout=10) as client:
            model = client.get_model(MODEL_ID)
        limits, n_links = model.joint_limits, len(model.link_names)
        if n_links != 8:  # the floor was started for 8 links: restart it for this model's count
            floor.terminate()
            floor.wait()
            floor = subprocess.Popen(
                [sys.executable, __file__, "--serve-floor", str(floor_port), str(n_links), "64"])
        grpc.channel_ready_future(grpc.insecure_channel(f"127.0.0.1:{floor_port}")).result(timeout=30)
        print(f"load average {os.getloadavg()[0]:.2f} at the start", flush=True)
        in_process = [in_process_samples_per_s(evaluate, limits, repeats=20)]
        print("| scenario | server | req/s | samples/s | p50 ms | p99 ms |\n|" + "---|" * 6, flush=True)
        targets = {"rndf": (rndf_port, metrics_port)}
        if other is not None:
            targets["rndf-b"] = (other_port, other_metrics_port)
        for scenario in args.scenarios:
            timing = (scenario, args.duration, args.warmup, limits, args.connections)
            rounds = []
            for _ in range(args.rounds):  # interleaved: the machine's load falls on every server alike
                reports = {"floor": summary(load(f"127.0.0.1:{floor_port}", *timing))}
                for name, (port, mport) in targets.items():
                    before = batch_histogram(mport)
                    reports[name] = summary(load(f"127.0.0.1:{port}", *timing))
                    reports[name]["batch_size_passes"] = histogram_delta(before, batch_histogram(mport))
                rounds.append(reports)
                for name, r in reports.items():
                    print(f"| {scenario} | {name} | {r['req_s']:.0f} | {r['samples_s']:,.0f} "
                          f"| {r['p50_ms']:.2f} | {r['p99_ms']:.2f} |", flush=True)
                for name in targets:
                    r, f = reports[name], reports["floor"]
                    print(f"|  | {name} / floor | {r['req_s'] / f['req_s']:.2f} | | "
                          f"{r['p50_ms'] / f['p50_ms']:.2f} | |  batch sizes (le: passes, including "
                          f"warm-up) {r['batch_size_passes']}", flush=True)
            entry: dict[str, Any] = {"rounds": rounds, **rounds[-1]}
            for name in targets:
                entry[f"{name}_over_floor_median"] = {
                    "req_s": statistics.median(r[name]["req_s"] / r["floor"]["req_s"] for r in rounds),
                    "p50": statistics.median(r[name]["p50_ms"] / r["floor"]["p50_ms"] for r in rounds)}
                if args.rounds > 1:
                    m = entry[f"{name}_over_floor_median"]
                    print(f"|  | {name} / floor, median of {args.rounds} rounds | {m['req_s']:.2f} | | "
                          f"{m['p50']:.2f} | |", flush=True)
            results["scenarios"][scenario] = entry
        in_process.append(in_process_samples_per_s(evaluate, limits, repeats=20))
    finally:
        servers = [p for p in (floor, server, other) if p is not None]
        for process in servers:
            process.terminate()
        for process in servers:
            process.wait()
        stack.close()
    results["in_process_samples_per_s"] = in_process  # before and after the scenarios
    results["load_average_end"] = os.getloadavg()
    print(f"in-process fast path, batch {IN_PROCESS_BATCH}, before and after the scenarios: "
          + " and ".join(f"{x:,.0f}" for x in in_process) + " samples/s")
    if "cloud-64" in results["scenarios"]:
        for name in ("rndf", "rndf-b") if other is not None else ("rndf",):
            rounds = results["scenarios"]["cloud-64"]["rounds"]
            samples = statistics.median(r[name]["samples_s"] for r in rounds)
            print(f"cloud-64 through {name} (median of the rounds): "
                  + " and ".join(f"{samples / x:.0%}" for x in in_process) + " of it")
    print(f"load average {results['load_average_end'][0]:.2f} at the end")
    if args.json:
        with open(args.json, "w") as out:
            json.dump(results, out, indent=2)


if __name__ == "__main__":
    main()
