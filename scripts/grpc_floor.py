#!/usr/bin/env python
"""The floor of a unary gRPC call on this machine, without our server's work.

    python scripts/grpc_floor.py [--work-us 0 1000 1300] [--points 0 1000] [--calls 500]

Starts a bare grpc Python server (a subprocess, as rndf-server is) whose Distance handler
does nothing but busy-wait the given microseconds and return a prepared response, and
times blocking calls to it from this process (p50 of ``--calls``). ``--points N`` sends
and returns what a 1 configuration x N points cloud call carries (q (1, 7) and points
(N, 3) in the request, distances (1, N, 8) in the response; 0: empty messages). The
difference between the p50 and the handler's work is what the transport costs a call of
that length and size: read it beside rndf-bench's latencies (and the server's own
``rndf_request_seconds``) to see how much of them is ours.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

import grpc
import numpy as np

from rndf.ports import free_port
from rndf_client._gen.rndf.v1 import rndf_service_pb2, rndf_service_pb2_grpc
from rndf_client.wire import encode


def cloud_request(points: int) -> rndf_service_pb2.DistanceRequest:
    if not points:
        return rndf_service_pb2.DistanceRequest()
    return rndf_service_pb2.DistanceRequest(
        model_id="iiwa-rndf-k64",
        q=encode(np.zeros((1, 7), np.float32)),
        points=encode(np.zeros((points, 3), np.float32)),
        point_mode=rndf_service_pb2.POINT_MODE_CLOUD,
    )


def cloud_response(points: int) -> rndf_service_pb2.DistanceResponse:
    if not points:
        return rndf_service_pb2.DistanceResponse()
    # The id and version only give the message a real reply's size: they need not follow the
    # bundled models' versions.
    return rndf_service_pb2.DistanceResponse(
        model_id="iiwa-rndf-k64", model_version="1.6.0", distance=encode(np.zeros((1, points, 8), np.float32))
    )


def serve(port: int, work_s: float, points: int) -> None:
    from concurrent.futures import ThreadPoolExecutor

    response = cloud_response(points)

    class BusyServicer(rndf_service_pb2_grpc.RndfServiceServicer):
        def Distance(self, request, context):
            start = time.perf_counter()
            while time.perf_counter() - start < work_s:
                pass
            return response

    server = grpc.server(ThreadPoolExecutor(max_workers=8))
    rndf_service_pb2_grpc.add_RndfServiceServicer_to_server(BusyServicer(), server)
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    server.wait_for_termination()


def measure(work_us: float, points: int, calls: int) -> float:
    """p50 in ms of ``calls`` blocking Distance calls to a server busy ``work_us`` per call."""
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, __file__, "--serve", str(port), str(work_us * 1e-6), str(points)]
    )
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            grpc.channel_ready_future(channel).result(timeout=30)
            stub = rndf_service_pb2_grpc.RndfServiceStub(channel)
            request = cloud_request(points)
            for _ in range(50):  # warm-up
                stub.Distance(request)
            times = []
            for _ in range(calls):
                start = time.perf_counter()
                stub.Distance(request)
                times.append(time.perf_counter() - start)
        return statistics.median(times) * 1e3
    finally:
        server.terminate()
        server.wait()


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--serve":
        serve(int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work-us", type=float, nargs="+", default=[0, 1000, 1300])
    parser.add_argument("--points", type=int, nargs="+", default=[0, 1000])
    parser.add_argument("--calls", type=int, default=500)
    args = parser.parse_args()
    print("| points | handler work (ms) | call p50 (ms) | transport (ms) |\n|---|---|---|---|")
    for points in args.points:
        for work_us in args.work_us:
            p50 = measure(work_us, points, args.calls)
            print(f"| {points} | {work_us / 1e3:.3f} | {p50:.3f} | {p50 - work_us / 1e3:.3f} |", flush=True)


if __name__ == "__main__":
    main()
