#!/usr/bin/env python
"""The floor of a unary gRPC call on this machine, without our server's work.

    python scripts/grpc_floor.py [--work-us 0 200 500 1000] [--calls 500]

Starts a bare grpc Python server (a subprocess, as rndf-server is) whose Distance handler
does nothing but busy-wait the given microseconds and return an empty response, and
times blocking calls to it from this process (p50 of ``--calls``). The difference
between the p50 and the handler's work is what the transport costs a call of that
length: read it beside rndf-bench's latencies to see how much of them is ours.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import time

import grpc

from rndf_client._gen.rndf.v1 import rndf_service_pb2, rndf_service_pb2_grpc


def serve(port: int, work_s: float) -> None:
    from concurrent.futures import ThreadPoolExecutor

    class BusyServicer(rndf_service_pb2_grpc.RndfServiceServicer):
        def Distance(self, request, context):
            start = time.perf_counter()
            while time.perf_counter() - start < work_s:
                pass
            return rndf_service_pb2.DistanceResponse()

    server = grpc.server(ThreadPoolExecutor(max_workers=8))
    rndf_service_pb2_grpc.add_RndfServiceServicer_to_server(BusyServicer(), server)
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    server.wait_for_termination()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def measure(work_us: float, calls: int) -> float:
    """p50 in ms of ``calls`` blocking Distance calls to a server busy ``work_us`` per call."""
    port = free_port()
    server = subprocess.Popen([sys.executable, __file__, "--serve", str(port), str(work_us * 1e-6)])
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            grpc.channel_ready_future(channel).result(timeout=30)
            stub = rndf_service_pb2_grpc.RndfServiceStub(channel)
            request = rndf_service_pb2.DistanceRequest()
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
    if len(sys.argv) == 4 and sys.argv[1] == "--serve":
        serve(int(sys.argv[2]), float(sys.argv[3]))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work-us", type=float, nargs="+", default=[0, 200, 500, 1000])
    parser.add_argument("--calls", type=int, default=500)
    args = parser.parse_args()
    print("| handler work (ms) | call p50 (ms) | transport (ms) |\n|---|---|---|")
    for work_us in args.work_us:
        p50 = measure(work_us, args.calls)
        print(f"| {work_us / 1e3:.3f} | {p50:.3f} | {p50 - work_us / 1e3:.3f} |")


if __name__ == "__main__":
    main()
