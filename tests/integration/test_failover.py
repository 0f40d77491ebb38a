"""Failover across two real ``rndf-server`` processes: one client, both addresses, four
threads; SIGTERM one server mid-run and no request fails (gRPC's round_robin drops the
stopped server, its retryPolicy re-sends the calls it turned away or cancelled)."""

from __future__ import annotations

import json
import logging
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pytest

from rndf_client import DistanceClient, RndfError
from rndf_server.testing import make_checkpoint

THREADS = 4
STREAMS = 4
BEFORE_STOP_S = 1.5  # load on both servers before one is stopped
AFTER_STOP_S = 2.0  # load on the survivor after


def _server_command() -> list[str]:
    script = Path(sys.executable).with_name("rndf-server")
    return [str(script)] if script.exists() else [sys.executable, "-m", "rndf_server.main"]


def _free_ports(count: int) -> list[int]:
    """Ports free on 127.0.0.1 now (all held open together, so that they differ)."""
    sockets = [socket.socket() for _ in range(count)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


class ServerProcess:
    """One ``rndf-server`` subprocess on 127.0.0.1:``port``, metrics on ``metrics_port``."""

    def __init__(self, model_dir: Path, port: int, metrics_port: int) -> None:
        self.port, self.metrics_port = port, metrics_port
        self.log: list[dict] = []
        self._ready = threading.Event()
        self.process = subprocess.Popen(
            [
                *_server_command(),
                "--model-dir", str(model_dir),
                "--address", f"127.0.0.1:{port}",
                "--metrics-port", str(metrics_port),
                "--metrics-host", "127.0.0.1",
                "--grace-s", "5",
                "--torch-threads", "1",
                "--log-format", "json",
            ],
            stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
        )  # fmt: skip
        self._reader = threading.Thread(target=self._read_log, daemon=True)
        self._reader.start()

    def _read_log(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            entry = json.loads(line)
            self.log.append(entry)
            if re.search(r"listening on", entry["message"]):
                self._ready.set()

    def wait_ready(self, timeout: float = 60.0) -> None:
        assert self._ready.wait(timeout), f"the server on port {self.port} did not start: {self.log}"

    def requests_served(self, method: str = "Distance") -> float:
        """``rndf_requests_total`` of ``method`` with code OK, read from the metrics port."""
        url = f"http://127.0.0.1:{self.metrics_port}/metrics"
        with urllib.request.urlopen(url, timeout=10) as response:
            text = response.read().decode()
        pattern = re.compile(r"^rndf_requests_total\{(?P<labels>[^}]*)\} (?P<value>\S+)$", re.MULTILINE)
        total = 0.0
        for match in pattern.finditer(text):
            labels = dict(re.findall(r'(\w+)="([^"]*)"', match["labels"]))
            if labels.get("method") == method and labels.get("code") == "OK":
                total += float(match["value"])
        return total

    def stop(self, timeout: float = 30.0) -> int:
        self.process.send_signal(signal.SIGTERM)
        return self.process.wait(timeout=timeout)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self._reader.join(5)
        if self.process.stderr is not None:
            self.process.stderr.close()


@pytest.fixture
def two_servers(tmp_path):
    make_checkpoint(tmp_path / "arm.safetensors", model_id="arm")
    ports = _free_ports(4)
    servers = [ServerProcess(tmp_path, ports[0], ports[1]), ServerProcess(tmp_path, ports[2], ports[3])]
    try:
        for server in servers:
            server.wait_ready()
        yield servers
    finally:
        for server in servers:
            server.close()


def test_a_stopped_server_costs_no_request(two_servers, caplog):
    """Four threads of unary calls and four streams; the streams on the stopped server
    end with UNAVAILABLE once drained and reopen on the other (the SDK logs each reopening)."""
    first, second = two_servers
    q, points = np.zeros((2, 7), np.float32), np.full((2, 3), 0.3, np.float32)
    stop = threading.Event()
    failures: list[BaseException] = []
    done = [0] * THREADS
    done_after_stop = [0] * THREADS
    stopped = threading.Event()
    stream_futures: list[Future] = []

    addresses = [f"localhost:{first.port}", f"localhost:{second.port}"]
    with caplog.at_level(logging.INFO, logger="rndf_client"), DistanceClient(addresses, timeout=10) as client:
        end = time.monotonic() + 30
        while not (first.requests_served() and second.requests_served()):  # both connections up
            assert time.monotonic() < end, "round_robin never used both servers"
            client.distance(q, points, mode="paired")
        # opened one after another with no other call in between: round_robin puts two on each
        streams = [client.stream() for _ in range(STREAMS)]

        def load(worker: int) -> None:
            while not stop.is_set():
                try:
                    client.distance(q, points, mode="paired")
                except RndfError as exc:  # counted, and the load goes on
                    failures.append(exc)
                    continue
                done[worker] += 1
                if stopped.is_set():
                    done_after_stop[worker] += 1

        def load_streams() -> None:
            while not stop.is_set():
                stream_futures.extend(stream.distance(q, points, mode="paired") for stream in streams)
                time.sleep(0.01)

        threads = [threading.Thread(target=load, args=(i,)) for i in range(THREADS)]
        threads.append(threading.Thread(target=load_streams))
        for thread in threads:
            thread.start()
        time.sleep(BEFORE_STOP_S)
        served_by_first = first.requests_served()  # before it goes
        stopped.set()
        assert first.stop() == 0
        time.sleep(AFTER_STOP_S)
        stop.set()
        for thread in threads:
            thread.join(30)
        for stream in streams:
            stream.close(timeout=30)
    served_by_second = second.requests_served()

    errors = sorted({str(e) for e in failures})
    assert not failures, f"{len(failures)} of {sum(done) + len(failures)} requests failed: {errors[:5]}"
    assert served_by_first > 0 and served_by_second > 0, (served_by_first, served_by_second)
    assert all(n > 0 for n in done_after_stop), done_after_stop  # every thread kept going
    stream_errors = [e for e in (f.exception(timeout=30) for f in stream_futures) if e is not None]
    kinds = sorted({str(e) for e in stream_errors})
    assert not stream_errors, f"{len(stream_errors)} of {len(stream_futures)} queries failed: {kinds[:5]}"
    reopened = [r for r in caplog.records if "reopening" in r.getMessage()]
    assert reopened and all("UNAVAILABLE" in r.getMessage() for r in reopened), [
        r.getMessage() for r in reopened
    ]


def test_the_client_skips_a_replica_whose_health_is_not_serving(tmp_path):
    """Client-side health checking (healthCheckConfig in the service config): a replica with
    no model reports NOT_SERVING, and round_robin sends it nothing, so no call gets its
    NOT_FOUND; the same holds for a replica in its drain notice."""
    from rndf_server.app import run_server
    from rndf_server.config import ServerConfig

    models = tmp_path / "models"
    make_checkpoint(models / "arm.safetensors", model_id="arm")
    settings = {"address": "127.0.0.1:0", "torch_threads": 1, "drain_notice_s": 0.0, "model_poll_s": 0.0}
    with (
        run_server(ServerConfig(model_dir=models, **settings)) as healthy,
        run_server(ServerConfig(model_dir=tmp_path / "empty", **settings)) as empty,
        DistanceClient([healthy.address, empty.address], timeout=10) as client,
    ):
        for _ in range(40):
            assert client.distance(np.zeros((1, 7)), np.full((1, 3), 0.3)).d.shape == (1, 8)
        served = healthy.metrics.registry.get_sample_value(
            "rndf_requests_total", {"method": "Distance", "code": "OK"}
        )
        refused = empty.metrics.registry.get_sample_value(
            "rndf_requests_total", {"method": "Distance", "code": "NOT_FOUND"}
        )
    assert served == 40 and not refused
