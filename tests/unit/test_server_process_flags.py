"""rndf_server.processes without starting workers: their flags, the port check, the config."""

from __future__ import annotations

import os
import socket

import pytest

from rndf_server.config import ServerConfig, config_from_args
from rndf_server.errors import StartupError
from rndf_server.processes import _claim_port, _worker_argv


def test_workers_take_the_supervisors_flags_then_one_process_on_the_shared_port():
    flags = ["--processes", "2", "--metrics-port", "9464", "--grace-s", "3"]
    config = config_from_args(flags, environ={})
    argv = _worker_argv(config, flags, "127.0.0.1:5000")
    worker = config_from_args(argv, environ={"RNDF_PROCESSES": "4"})  # the flags win over the environment
    assert worker.processes == 1 and worker.reuse_port and worker.metrics_port == 0
    assert worker.address == "127.0.0.1:5000" and worker.grace_s == 3.0
    assert worker.torch_threads == max(1, (os.cpu_count() or 1) // 2)


def test_an_explicit_torch_thread_count_is_kept():
    flags = ["--processes", "3", "--torch-threads", "5"]
    config = config_from_args(flags, environ={})
    worker = config_from_args(_worker_argv(config, flags, "h:1"), environ={})
    assert worker.torch_threads == 5


def test_processes_must_be_positive():
    with pytest.raises(StartupError, match="processes"):
        ServerConfig(processes=0)


def test_the_port_check_refuses_a_port_in_use_and_picks_one_for_0():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(StartupError, match="cannot listen"):
            _claim_port("127.0.0.1", taken.getsockname()[1])
    assert _claim_port("127.0.0.1", 0) > 0
