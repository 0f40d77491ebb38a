"""Several server processes on one port: ``rndf-server --processes N``.

One Python process serves its gRPC front end (decoding, validation, encoding, the
batcher's bookkeeping) under one GIL. With ``--processes N`` the ``rndf-server`` process
becomes a supervisor that starts N worker processes, each a whole ``rndf-server`` with its
own copy of the models, all bound to the same address with SO_REUSEPORT (grpc's
``grpc.so_reuseport``): the kernel hands each new TCP connection to one of them. So:

- one connection stays with one worker: a client spreads its calls over the workers only
  through several connections (several channels, each with
  ``("grpc.use_local_subchannel_pool", 1)``, or several client processes);
- requests of different workers are never batched together (each has its own batcher);
- planning scenes live in the worker that registered them: a scene_id is NOT_FOUND on a
  connection that another worker holds. Use scenes over one channel (one connection);
- memory is N times one server's (a model copy each);
- each worker gets cores / N torch threads unless ``--torch-threads`` says otherwise.

Metrics: the workers write theirs to files in a private directory (prometheus_client's
multiprocess mode, ``PROMETHEUS_MULTIPROC_DIR``) and the supervisor serves all of them on
the one ``--metrics-port``: counters and histograms summed over the workers, the queue
gauge summed over the live workers, ``rndf_model_info`` the maximum (0 for a model a
worker unloaded). The supervisor checks that the port is free before starting the
workers (a port in use stays an error), passes a stop signal on to every worker (each
drains as a single server does) and, if a worker dies, stops the others and exits 1, so
that the orchestrator restarts the whole server. A supervisor that dies without passing a
stop on (SIGKILL, a crash) takes its workers with it: on Linux each worker asks the kernel for
a SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``, ``follow_supervisor``) and drains
as on any stop, so no orphan keeps the port; elsewhere the workers outlive it.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any

from rndf_server.config import ServerConfig
from rndf_server.errors import StartupError

__all__ = ["MULTIPROC_ENV", "SUPERVISOR_ENV", "follow_supervisor", "supervise"]

logger = logging.getLogger(__name__)

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"  # prometheus_client reads it when it is imported
SUPERVISOR_ENV = "RNDF_SUPERVISOR_PID"  # a worker's supervisor, whose death stops the worker
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_POLL_S = 0.1
_KILL_AFTER_S = 5.0  # beyond a worker's own drain (drain_notice_s + grace_s)


def _split_address(address: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    try:
        return host, int(port)
    except ValueError:
        raise StartupError(f"address must be HOST:PORT, got {address!r}") from None


def _claim_port(host: str, port: int) -> int:
    """``port`` if nobody listens on it (a free one for 0): bound once without
    SO_REUSEPORT, so that a port in use is an error, as for a single server."""
    bind_host = host.strip("[]") or "0.0.0.0"
    family = socket.AF_INET6 if ":" in bind_host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((bind_host, port))
        except OSError as exc:
            raise StartupError(f"cannot listen on {host}:{port}: {exc}; pick another with --address") from exc
        return int(sock.getsockname()[1])


def _worker_argv(config: ServerConfig, argv: Sequence[str], address: str) -> list[str]:
    """The worker's flags: the supervisor's, then (argparse keeps the last) one process on
    the shared port, metrics in the shared directory and not served by the worker, and,
    unless --torch-threads was set, the machine's cores shared out among the workers."""
    extra = ["--processes", "1", "--reuse-port", "--address", address, "--metrics-port", "0"]
    if not config.torch_threads:
        extra += ["--torch-threads", str(max(1, (os.cpu_count() or 1) // config.processes))]
    return [*argv, *extra]


def _serve_metrics(host: str, port: int, directory: str) -> tuple[Any, int]:
    from prometheus_client import CollectorRegistry, start_http_server
    from prometheus_client.multiprocess import MultiProcessCollector

    registry = CollectorRegistry()
    MultiProcessCollector(registry, path=directory)
    httpd, _ = start_http_server(port, addr=host or "0.0.0.0", registry=registry)
    return httpd, int(httpd.server_port)


def supervise(config: ServerConfig, argv: Sequence[str], should_stop: Callable[[], bool]) -> int:
    """Run ``config.processes`` workers on ``config.address`` until ``should_stop()`` or a
    worker exits; returns the exit code (0 after a stop, 1 when a worker failed).

    Raises:
        StartupError: the port is in use, or the metrics port cannot be served.
    """
    if not hasattr(socket, "SO_REUSEPORT"):
        raise StartupError("--processes needs SO_REUSEPORT (Linux, BSD, macOS)")
    host, port = _split_address(config.address)
    port = _claim_port(host, port)
    address = f"{host}:{port}"
    directory = tempfile.mkdtemp(prefix="rndf-metrics-")
    env = {**os.environ, MULTIPROC_ENV: directory, SUPERVISOR_ENV: str(os.getpid())}
    httpd = None
    workers: list[subprocess.Popen[bytes]] = []
    code = 0
    try:
        if config.metrics_port:
            try:
                httpd, metrics_port = _serve_metrics(config.metrics_host, config.metrics_port, directory)
            except OSError as exc:
                raise StartupError(f"cannot serve metrics on port {config.metrics_port}: {exc}") from exc
        command = [sys.executable, "-m", "rndf_server.main", *_worker_argv(config, argv, address)]
        workers = [subprocess.Popen(command, env=env) for _ in range(config.processes)]
        logger.info("rndf-server: %d worker processes (pids %s) on %s with SO_REUSEPORT; metrics %s",
                    len(workers), ", ".join(str(w.pid) for w in workers), address,
                    f"{config.metrics_host}:{metrics_port}" if httpd is not None else "off")
        while not should_stop():
            dead = [w for w in workers if w.poll() is not None]
            if dead:
                logger.error("worker %d exited with %s: stopping the others", dead[0].pid, dead[0].returncode)
                code = 1
                break
            time.sleep(_POLL_S)
    finally:
        _stop_workers(workers, config.drain_notice_s + config.grace_s + _KILL_AFTER_S)
        if httpd is not None:
            httpd.shutdown()
            httpd.server_close()
        shutil.rmtree(directory, ignore_errors=True)
    return code


def follow_supervisor() -> bool:
    """In a worker (``SUPERVISOR_ENV`` set): have the kernel send this process SIGTERM when
    its parent dies, and send it now if the parent already has (the supervisor died before
    the request took effect). Call it once the stop signals' handlers are installed. Returns
    whether the request took (Linux); False elsewhere or outside a worker."""
    supervisor = os.environ.get(SUPERVISOR_ENV)
    if not supervisor or not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            logger.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d): this worker outlives its "
                           "supervisor", ctypes.get_errno())
            return False
    except (OSError, AttributeError) as exc:
        logger.warning("no prctl (%s): this worker outlives its supervisor", exc)
        return False
    if os.getppid() != int(supervisor):  # the supervisor is gone already
        os.kill(os.getpid(), signal.SIGTERM)
    return True


def _stop_workers(workers: list[subprocess.Popen[bytes]], timeout_s: float) -> None:
    """SIGTERM to every live worker (each drains), SIGKILL to any still there after ``timeout_s``."""
    for worker in workers:
        if worker.poll() is None:
            worker.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for worker in workers:
        try:
            worker.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            logger.error("worker %d did not stop within %.1f s: killed", worker.pid, timeout_s)
            worker.kill()
            worker.wait()
