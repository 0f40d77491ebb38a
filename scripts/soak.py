"""A long mixed load on loopback against a real ``rndf-server``: errors, latency per minute, memory.

    python scripts/soak.py --minutes 10 --concurrency 8        # the bundled models
    python scripts/soak.py --minutes 1 --model-dir DIR --json soak.json

Starts ``rndf-server`` (its own process, metrics on a loopback port), then runs
``--concurrency`` closed-loop client threads for ``--minutes``, each drawing its next call
from a fixed mix: paired Distance (B = 64, half with dd/dq), cloud Distance (1 x 1,000
points, min over links with dd/dq), CheckCollision (16 configurations x 500 points), a
StreamDistance call of 20 queries, and a malformed request (NaN in q), which must come
back INVALID_ARGUMENT. Samples the server's resident memory every 10 s. Prints the
requests and errors (any status a valid request should not get), p50 / p99 of the first
and the last minute, and RSS at start and end; exits 1 on any error.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np

from rndf.ports import free_port
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc as pb_grpc
from rndf_client.wire import encode

M = 7  # the iiwa's joints; --model-dir models must have 7 too
JOINT_LIMIT = 2.0  # rad: inside every iiwa joint's limits


@dataclass
class Record:
    lock: threading.Lock = field(default_factory=threading.Lock)
    samples: list[tuple[float, str, float]] = field(default_factory=list)  # (t, kind, seconds)
    errors: Counter = field(default_factory=Counter)  # (kind, code) of unexpected outcomes
    expected_refusals: int = 0

    def add(self, t: float, kind: str, seconds: float) -> None:
        with self.lock:
            self.samples.append((t, kind, seconds))


def _requests(rng: np.random.Generator):
    def q(b: int) -> np.ndarray:
        return rng.uniform(-JOINT_LIMIT, JOINT_LIMIT, (b, M)).astype(np.float32)

    def pts(n: int) -> np.ndarray:
        return rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.2], (n, 3)).astype(np.float32)

    kind = rng.choice(
        ["paired", "cloud", "collision", "stream", "malformed"], p=[0.35, 0.25, 0.2, 0.15, 0.05]
    )
    if kind == "paired":
        return kind, pb.DistanceRequest(
            q=encode(q(64)),
            points=encode(pts(64)),
            point_mode=pb.POINT_MODE_PAIRED,
            return_jacobian=bool(rng.integers(2)),
        )
    if kind == "cloud":
        return kind, pb.DistanceRequest(
            q=encode(q(1)),
            points=encode(pts(1000)),
            point_mode=pb.POINT_MODE_CLOUD,
            min_over_links=True,
            return_jacobian=True,
        )
    if kind == "collision":
        return kind, pb.CheckCollisionRequest(
            q=encode(q(16)), obstacle_points=encode(pts(500)), safety_margin=0.02
        )
    if kind == "stream":
        queries = [
            pb.StreamDistanceRequest(
                request_id=str(i),
                distance=pb.DistanceRequest(
                    q=encode(q(8)), points=encode(pts(8)), point_mode=pb.POINT_MODE_PAIRED
                ),
            )
            for i in range(20)
        ]
        return kind, queries
    bad = q(4)
    bad[1, 2] = np.nan
    return kind, pb.DistanceRequest(q=encode(bad), points=encode(pts(4)), point_mode=pb.POINT_MODE_PAIRED)


def _worker(address: str, stop: threading.Event, started: float, record: Record, seed: int) -> None:
    rng = np.random.default_rng(seed)
    with grpc.insecure_channel(address) as channel:
        stub = pb_grpc.RndfServiceStub(channel)
        while not stop.is_set():
            kind, request = _requests(rng)
            t0 = time.perf_counter()
            try:
                if kind == "stream":
                    answers = list(stub.StreamDistance(iter(request), timeout=30))
                    if len(answers) != len(request) or any(
                        a.WhichOneof("result") != "distance" for a in answers
                    ):
                        record.errors[(kind, "unanswered or failed query")] += 1
                        continue
                elif kind == "collision":
                    stub.CheckCollision(request, timeout=30)
                else:
                    stub.Distance(request, timeout=30)
                if kind == "malformed":
                    record.errors[(kind, "answered")] += 1
                    continue
            except grpc.RpcError as exc:
                if kind == "malformed" and exc.code() == grpc.StatusCode.INVALID_ARGUMENT:
                    with record.lock:
                        record.expected_refusals += 1
                else:
                    record.errors[(kind, exc.code().name)] += 1
                continue
            record.add(time.monotonic() - started, kind, time.perf_counter() - t0)


def _rss_mib(pid: int) -> float:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmRSS:\s+(\d+) kB", text).group(1)) / 1024


def _percentiles(seconds: list[float]) -> tuple[float, float]:
    if not seconds:
        return float("nan"), float("nan")
    ms = np.array(seconds) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--concurrency", type=int, default=8)
    parser.add_argument("--model-dir", type=Path, default=None, help="default: the bundled models")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)

    port, metrics_port = free_port(), free_port()
    address = f"127.0.0.1:{port}"
    command = [
        str(Path(sys.executable).with_name("rndf-server")),
        "--address",
        address,
        "--metrics-port",
        str(metrics_port),
        "--torch-threads",
        "1",
    ]
    if args.model_dir is not None:
        command += ["--model-dir", str(args.model_dir)]
    server = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        assert server.stderr is not None
        for line in server.stderr:
            if "listening on" in line:
                break
        else:
            print("rndf-server did not start", file=sys.stderr)
            return 1
        threading.Thread(target=lambda: [None for _ in server.stderr], daemon=True).start()  # drain its log
        record, stop = Record(), threading.Event()
        started = time.monotonic()
        rss = [(0.0, _rss_mib(server.pid))]
        workers = [
            threading.Thread(target=_worker, args=(address, stop, started, record, i), daemon=True)
            for i in range(args.concurrency)
        ]
        for worker in workers:
            worker.start()
        duration = args.minutes * 60
        while (elapsed := time.monotonic() - started) < duration:
            time.sleep(min(10.0, duration - elapsed))
            rss.append((time.monotonic() - started, _rss_mib(server.pid)))
            print(
                f"{elapsed / 60:5.1f} min: {len(record.samples)} requests, {sum(record.errors.values())} "
                f"errors, RSS {rss[-1][1]:.0f} MiB",
                file=sys.stderr,
            )
        stop.set()
        for worker in workers:
            worker.join(60)
        first = [s for t, _, s in record.samples if t < 60]
        last = [s for t, _, s in record.samples if t >= duration - 60]
        by_kind = Counter(kind for _, kind, _ in record.samples)
        figures = {
            "minutes": args.minutes,
            "concurrency": args.concurrency,
            "requests_ok": len(record.samples),
            "by_kind": dict(by_kind),
            "malformed_refused_as_expected": record.expected_refusals,
            "errors": {f"{k}:{c}": n for (k, c), n in record.errors.items()},
            "first_minute_ms": dict(zip(("p50", "p99"), _percentiles(first), strict=True)),
            "last_minute_ms": dict(zip(("p50", "p99"), _percentiles(last), strict=True)),
            "rss_mib": {"start": rss[0][1], "end": rss[-1][1], "max": max(r for _, r in rss)},
        }
        first_ms, last_ms, rss_mib = figures["first_minute_ms"], figures["last_minute_ms"], figures["rss_mib"]
        errors = sum(record.errors.values())
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(by_kind.items()))
        print(
            f"{args.minutes:g} min at concurrency {args.concurrency}: {figures['requests_ok']} requests "
            f"({kinds}), {errors} errors{' ' + str(figures['errors']) if errors else ''}, "
            f"{record.expected_refusals} malformed requests refused INVALID_ARGUMENT as expected; "
            f"p50 / p99 first minute {first_ms['p50']:.2f} / {first_ms['p99']:.2f} ms, "
            f"last minute {last_ms['p50']:.2f} / {last_ms['p99']:.2f} ms; server RSS "
            f"{rss_mib['start']:.0f} MiB at start, {rss_mib['end']:.0f} MiB at end (max {rss_mib['max']:.0f})"
        )
        if args.json is not None:
            args.json.write_text(json.dumps(figures, indent=2) + "\n")
        return 0 if not record.errors else 1
    finally:
        server.terminate()
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()


if __name__ == "__main__":
    sys.exit(main())
