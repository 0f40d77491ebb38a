"""``rndf-server --processes N``: N worker processes on one port (SO_REUSEPORT), one
metrics view (rndf_server.processes)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rndf.ports import free_port
from rndf_client import DistanceClient, Unavailable
from rndf_server.main import main
from rndf_server.testing import make_checkpoint

pytestmark = pytest.mark.skipif(not hasattr(socket, "SO_REUSEPORT"), reason="needs SO_REUSEPORT")

CONNECTIONS = 16  # each worker gets none of them with probability 2 * 2**-16


def children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry))
    return found


def start_time(pid: int) -> str | None:
    """The process's start time (clock ticks after boot), None once it is gone: a pid alone
    may be reused by another process."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except OSError:
        return None


def process_state(pid: int) -> str | None:
    """R, S, Z (a zombie, gone but not yet reaped)...; None once it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return None


def socket_table(port: int, state: str) -> set[str]:
    """Socket inodes of the TCP sockets in ``state`` ("01" established, "0A" listening)
    whose local port is ``port``."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == state:
                inodes.add(fields[9])
    return inodes


def socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def counter(text: str, name: str, **labels: str) -> float:
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name + "{") and all(f'{k}="{v}"' in line for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("processes-model")
    make_checkpoint(directory / "arm.safetensors", model_id="arm")
    return directory


def test_two_processes_share_one_port_and_one_metrics_view(model_dir):
    port, metrics_port = free_port(), free_port()
    supervisor = subprocess.Popen(
        [sys.executable, "-m", "rndf_server.main", "--processes", "2", "--address", f"127.0.0.1:{port}",
         "--metrics-port", str(metrics_port), "--model-dir", str(model_dir), "--drain-notice-s", "0",
         "--model-poll-s", "0", "--log-level", "WARNING"])
    clients: list[DistanceClient] = []
    try:
        rng = np.random.default_rng(0)
        q = rng.uniform(-1, 1, (4, 7)).astype(np.float32)
        p = rng.uniform(-0.5, 0.5, (4, 3)).astype(np.float32)
        calls = 0
        deadline = time.monotonic() + 120
        while len(socket_table(port, "0A")) < 2:  # both workers listening
            assert supervisor.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        # own connections: a channel of its own subchannel pool opens a new TCP connection
        for _ in range(CONNECTIONS):
            client = DistanceClient(f"127.0.0.1:{port}", timeout=60,
                                    channel_options=[("grpc.use_local_subchannel_pool", 1)])
            clients.append(client)
        answers = []
        for client in clients:
            while True:  # until that connection's worker has loaded its model
                calls += 1
                try:
                    answers.append(client.distance(q, p, mode="paired").d)
                    break
                except Unavailable:
                    calls -= 1  # answered UNAVAILABLE (still loading): not an OK call
                    assert time.monotonic() < deadline
                    time.sleep(0.2)
        for answer in answers[1:]:  # the same model in each worker: the same answer
            np.testing.assert_array_equal(answer, answers[0])

        workers = children(supervisor.pid)
        assert len(workers) == 2, f"children of the supervisor: {workers}"
        started = {pid: start_time(pid) for pid in workers}
        connections = socket_table(port, "01")
        per_worker = [len(socket_inodes(pid) & connections) for pid in workers]
        assert sum(per_worker) == CONNECTIONS, f"per worker {per_worker}, on the port {len(connections)}"
        assert min(per_worker) >= 1, f"connections per worker: {per_worker}"

        text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10).read().decode()
        served = [line for line in text.splitlines() if line.startswith("rndf_requests_total")]
        assert counter(text, "rndf_requests_total", method="Distance", code="OK") == calls, (calls, served)
        assert counter(text, "rndf_samples_total", model="arm") >= calls * 4
        assert counter(text, "rndf_model_info", model="arm") == 1.0  # the max over the workers
    finally:
        for client in clients:
            client.close()
        supervisor.send_signal(signal.SIGTERM)
        code = supervisor.wait(timeout=60)
    assert code == 0
    assert all(start_time(pid) != started[pid] for pid in workers)  # the workers are gone (reaped)


def test_a_port_in_use_is_an_error_before_any_worker_starts(model_dir, caplog):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        started = time.monotonic()
        code = main(["--processes", "2", "--address", f"127.0.0.1:{port}", "--model-dir", str(model_dir)],
                    restore_signal_handlers=True)
    assert code == 1
    assert time.monotonic() - started < 10
    assert any(re.search(rf"cannot listen on 127\.0\.0\.1:{port}", r.getMessage()) for r in caplog.records)


def test_the_workers_stop_when_the_supervisor_is_killed(model_dir):
    """SIGKILL leaves the supervisor no chance to stop its workers: the kernel's parent-death
    signal does (Linux), so no orphan keeps the port."""
    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux's")
    port = free_port()
    supervisor = subprocess.Popen(
        [sys.executable, "-m", "rndf_server.main", "--processes", "2", "--address", f"127.0.0.1:{port}",
         "--model-dir", str(model_dir), "--drain-notice-s", "0", "--grace-s", "1", "--model-poll-s", "0",
         "--log-level", "WARNING"])
    deadline = time.monotonic() + 120
    while len(socket_table(port, "0A")) < 2:  # both workers listening
        assert supervisor.poll() is None and time.monotonic() < deadline
        time.sleep(0.1)
    workers = children(supervisor.pid)
    assert len(workers) == 2
    started = {pid: start_time(pid) for pid in workers}
    supervisor.kill()
    supervisor.wait(timeout=10)
    deadline = time.monotonic() + 30
    while True:
        alive = [pid for pid in workers if start_time(pid) == started[pid] and process_state(pid) != "Z"]
        if not alive:
            break
        assert time.monotonic() < deadline, f"workers {alive} outlived their supervisor"
        time.sleep(0.2)
    assert not socket_table(port, "0A")  # nobody listens on the port any more
