"""Starting and stopping: model directories good and bad, bearer tokens, TLS, draining
streams, the ``rndf-server`` entry point, and SIGTERM under load in a real process."""

from __future__ import annotations

import json
import logging
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc as pb_grpc
from rndf_client.wire import decode, encode
from rndf_server.app import run_server
from rndf_server.config import ServerConfig
from rndf_server.errors import StartupError
from rndf_server.main import main
from rndf_server.testing import make_checkpoint

Q = np.zeros((2, 7), np.float32)
P = np.full((2, 3), 0.3, np.float32)


def config(model_dir: Path, **kwargs) -> ServerConfig:
    kwargs.setdefault("drain_notice_s", 0.0)
    kwargs.setdefault("address", "127.0.0.1:0")
    return ServerConfig(model_dir=model_dir, torch_threads=1, **kwargs)


def distance(stub, metadata=None, timeout=10) -> pb.DistanceResponse:
    request = pb.DistanceRequest(q=encode(Q), points=encode(P), point_mode=pb.POINT_MODE_PAIRED)
    return stub.Distance(request, timeout=timeout, metadata=metadata)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("one-model")
    make_checkpoint(directory / "arm.safetensors", model_id="arm")
    return directory


def test_bad_checkpoints_are_logged_and_skipped(tmp_path, model_dir, caplog):
    shutil.copy(model_dir / "arm.safetensors", tmp_path / "arm.safetensors")
    (tmp_path / "garbage.safetensors").write_bytes(b"not a checkpoint")
    truncated = (model_dir / "arm.safetensors").read_bytes()[:-100]
    (tmp_path / "truncated.safetensors").write_bytes(truncated)
    (tmp_path / "notes.txt").write_text("ignored: not a checkpoint name")
    with (
        caplog.at_level(logging.ERROR, logger="rndf_server.hosting"),
        run_server(config(tmp_path)) as server,
    ):
        with grpc.insecure_channel(server.address) as channel:
            response = pb_grpc.RndfServiceStub(channel).ListModels(pb.ListModelsRequest(), timeout=10)
    assert [m.id for m in response.models] == ["arm"]
    skipped = [r.getMessage() for r in caplog.records if "refusing checkpoint" in r.getMessage()]
    assert len(skipped) == 2
    assert any("garbage.safetensors" in m for m in skipped) and any(
        "truncated.safetensors" in m for m in skipped
    )


@pytest.mark.parametrize("allow_no_models", [False, True])
def test_no_models_serves_nothing_and_says_so(tmp_path, caplog, allow_no_models):
    with (
        caplog.at_level(logging.WARNING),
        run_server(config(tmp_path / "missing", allow_no_models=allow_no_models)) as server,
    ):
        with grpc.insecure_channel(server.address) as channel:
            stub = pb_grpc.RndfServiceStub(channel)
            listing = stub.ListModels(pb.ListModelsRequest(), timeout=10)
            with pytest.raises(grpc.RpcError) as info:
                distance(stub)
            health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
    assert list(listing.models) == [] and listing.default_model_id == ""
    assert info.value.code() == grpc.StatusCode.NOT_FOUND and "no model loaded" in info.value.details()
    statuses = health_pb2.HealthCheckResponse
    # with no model a replica must not take traffic, unless asked to
    assert health.status == (statuses.SERVING if allow_no_models else statuses.NOT_SERVING)
    assert any("serving no models" in r.getMessage() for r in caplog.records)


def test_the_bundled_models_default_to_k64_and_a_directory_to_its_first_id(model_dir):
    bundled = ServerConfig(address="127.0.0.1:0", torch_threads=1)
    assert bundled.resolved_default_model == "iiwa-rndf-k64"
    with run_server(bundled) as server:
        assert server.registry.default_id == "iiwa-rndf-k64"
        assert sorted(server.registry) == ["iiwa-allegro", "iiwa-rndf-k128", "iiwa-rndf-k64"]
    assert ServerConfig(model_dir=model_dir).resolved_default_model == ""
    assert ServerConfig(default_model="iiwa-rndf-k128").resolved_default_model == "iiwa-rndf-k128"


def test_require_models_and_a_missing_default_stop_the_start(tmp_path, model_dir):
    with (
        pytest.raises(StartupError, match="require_models"),
        run_server(config(tmp_path, require_models=True)),
    ):
        pass
    with pytest.raises(StartupError, match="default model 'other' is not loaded"):
        with run_server(config(model_dir, default_model="other")):
            pass


def test_bearer_token_is_required_when_configured(model_dir):
    with run_server(config(model_dir, auth_tokens=("s3cret", "other"))) as server:
        with grpc.insecure_channel(server.address) as channel:
            stub = pb_grpc.RndfServiceStub(channel)
            for metadata in (None, [("authorization", "Bearer wrong")], [("authorization", "s3cret")]):
                with pytest.raises(grpc.RpcError) as info:
                    distance(stub, metadata)
                assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
                assert "bearer token" in info.value.details()
            with pytest.raises(grpc.RpcError) as info:
                list(stub.StreamDistance(iter([pb.StreamDistanceRequest(request_id="x")]), timeout=10))
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert decode(distance(stub, [("authorization", "Bearer s3cret")]).distance).shape == (2, 8)
            assert decode(distance(stub, [("authorization", "bearer other")]).distance).shape == (2, 8)
            # health stays open, for load balancers
            health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
            assert health.status == health_pb2.HealthCheckResponse.SERVING
        rejected = server.metrics.registry.get_sample_value(
            "rndf_requests_total", {"method": "Distance", "code": "UNAUTHENTICATED"}
        )
        assert rejected == 3


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_tls(tmp_path, model_dir):
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            str(key),
            "-out",
            str(cert),
            "-days",
            "1",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost,IP:127.0.0.1",
        ],
        check=True,
        capture_output=True,
        timeout=30,
    )
    with run_server(config(model_dir, tls_cert=cert, tls_key=key)) as server:
        credentials = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        with grpc.secure_channel(f"localhost:{server.port}", credentials) as channel:
            assert decode(distance(pb_grpc.RndfServiceStub(channel)).distance).shape == (2, 8)
        with grpc.insecure_channel(server.address) as channel:  # plaintext is refused
            with pytest.raises(grpc.RpcError) as info:
                distance(pb_grpc.RndfServiceStub(channel), timeout=5)
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE


def test_stopping_ends_open_streams_after_their_queries(model_dir):
    query = pb.StreamDistanceRequest(
        request_id="1",
        distance=pb.DistanceRequest(q=encode(Q), points=encode(P), point_mode=pb.POINT_MODE_PAIRED),
    )
    done = threading.Event()
    received, errors = [], []

    def queries():
        yield query
        done.wait(30)  # keep the stream open until the test ends

    with run_server(config(model_dir, grace_s=5)) as server:
        channel = grpc.insecure_channel(server.address)
        responses = pb_grpc.RndfServiceStub(channel).StreamDistance(queries(), timeout=30)

        def consume():
            try:
                for response in responses:
                    received.append(response)
            except grpc.RpcError as exc:
                errors.append(exc)

        consumer = threading.Thread(target=consume)
        consumer.start()
        deadline = time.monotonic() + 10
        while not received and time.monotonic() < deadline:
            time.sleep(0.01)
        started = time.monotonic()
    stop_seconds = time.monotonic() - started
    consumer.join(10)
    done.set()
    channel.close()
    assert [r.request_id for r in received] == ["1"] and received[0].WhichOneof("result") == "distance"
    assert len(errors) == 1 and errors[0].code() == grpc.StatusCode.UNAVAILABLE
    assert "draining" in errors[0].details()
    assert stop_seconds < 3  # the stream ended at once, not after the grace period


def test_main_exit_codes(tmp_path, capsys):
    assert main(["--max-batch-samples", "0"]) == 2
    assert "max_batch_samples must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["--no-such-flag"])
    assert info.value.code == 2
    assert main(["--model-dir", str(tmp_path), "--require-models", "--address", "127.0.0.1:0"]) == 1


def test_main_serves_until_stopped(model_dir, caplog):
    stop = threading.Event()
    codes = []
    thread = threading.Thread(
        target=lambda: codes.append(
            main(
                ["--model-dir", str(model_dir), "--address", "127.0.0.1:0", "--torch-threads", "1"], stop=stop
            )
        )
    )
    with caplog.at_level(logging.INFO, logger="rndf_server.app"):
        thread.start()
        deadline = time.monotonic() + 30
        while not any("listening on" in r.getMessage() for r in caplog.records):
            assert time.monotonic() < deadline and thread.is_alive()
            time.sleep(0.02)
        address = re.search(
            r"listening on (\S+)",
            next(r.getMessage() for r in caplog.records if "listening on" in r.getMessage()),
        ).group(1)
        with grpc.insecure_channel(address) as channel:
            assert decode(distance(pb_grpc.RndfServiceStub(channel)).distance).shape == (2, 8)
        stop.set()
        thread.join(30)
    assert codes == [0]


def _server_command() -> list[str]:
    script = Path(sys.executable).with_name("rndf-server")
    return [str(script)] if script.exists() else [sys.executable, "-m", "rndf_server.main"]


def test_sigterm_under_load_drains_in_flight_requests(tmp_path, model_dir):
    grace = 10.0
    process = subprocess.Popen(
        [
            *_server_command(),
            "--model-dir",
            str(model_dir),
            "--address",
            "127.0.0.1:0",
            "--grace-s",
            str(grace),
            "--log-format",
            "json",
            "--torch-threads",
            "1",
            "--max-batch-samples",
            "2048",
            "--drain-notice-s",
            "0.6",
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    log: list[dict] = []
    address: list[str] = []
    ready = threading.Event()

    def read_log():
        for line in process.stderr:
            entry = json.loads(line)
            log.append(entry)
            if match := re.search(r"listening on (\S+)", entry["message"]):
                address.append(match.group(1))
                ready.set()

    reader = threading.Thread(target=read_log, daemon=True)
    reader.start()
    try:
        assert ready.wait(60), f"the server did not start: {log}"
        channel = grpc.insecure_channel(address[0])
        stub = pb_grpc.RndfServiceStub(channel)
        distance(stub, timeout=30)  # connected and warm
        rng = np.random.default_rng(0)
        p = rng.uniform(-1, 1, (300, 3)).astype(np.float32)

        def request(n_configs: int) -> pb.DistanceRequest:  # n_configs x 300 samples with Jacobians
            q = rng.uniform(-2, 2, (n_configs, 7)).astype(np.float32)
            return pb.DistanceRequest(q=encode(q), points=encode(p), point_mode=pb.POINT_MODE_CLOUD,
                                      return_jacobian=True, min_over_links=True)

        started = time.monotonic()
        stub.Distance(request(20), timeout=60)
        one = time.monotonic() - started
        # 8 requests (all of them reach a handler thread and the queue) large enough to keep
        # the server busy for about 3 s, however fast it computes; at most 300 x 300 samples
        # (2.9 MB of answer each, under gRPC's 4 MiB)
        n_configs = max(20, min(300, int(20 * 0.375 / one)))
        futures = [stub.Distance.future(request(n_configs), timeout=60) for _ in range(8)]
        time.sleep(0.3)  # the requests reach the server and queue behind each other
        assert not all(f.done() for f in futures), "the load finished before SIGTERM: make it larger"
        signalled = time.monotonic()
        process.send_signal(signal.SIGTERM)
        time.sleep(0.2)
        # the drain's notice: health says NOT_SERVING on Check, and calls are still served
        health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
        assert health.status == health_pb2.HealthCheckResponse.NOT_SERVING
        during_notice = stub.Distance.future(
            pb.DistanceRequest(q=encode(Q), points=encode(P), point_mode=pb.POINT_MODE_PAIRED), timeout=60
        )
        time.sleep(max(0.0, signalled + 0.9 - time.monotonic()))
        with pytest.raises(grpc.RpcError) as info:  # after the notice new calls are turned away
            distance(stub, timeout=10)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        for future in futures:  # every call in flight at SIGTERM completes
            response = future.result(timeout=60)
            assert decode(response.jacobian).shape == (n_configs, 300, 7)
        assert decode(during_notice.result(timeout=60).distance).shape == (2, 8)
        assert process.wait(timeout=grace + 5) == 0
        assert time.monotonic() - signalled < grace
        channel.close()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        reader.join(5)
        process.stderr.close()
    messages = [entry["message"] for entry in log]
    assert "received SIGTERM: draining, then stopping" in messages
    assert any(m.startswith("stopped after draining") for m in messages)


def test_a_port_in_use_fails_at_once_and_says_how_to_pick_another(model_dir):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        started = time.monotonic()
        with pytest.raises(StartupError) as info, run_server(config(model_dir, address=f"127.0.0.1:{port}")):
            pass
    assert time.monotonic() - started < 5  # before loading any model
    assert f"cannot listen on 127.0.0.1:{port}" in str(info.value)
    assert "--address HOST:PORT (or RNDF_ADDRESS)" in str(info.value)


def test_health_keeps_answering_while_connections_age_out_under_watches(model_dir):
    """Every SDK channel opens a health Watch per connection. Connections closed by
    max_connection_age (0.2 s) while Watches are answered and statuses change must never
    stop the server: Check answers throughout, and the stop takes no grace period.
    (grpcio-health-checking's servicer deadlocked here: see rndf_server.health.) The run is
    on a daemon thread, so that a deadlock fails the test instead of hanging it."""
    stop_at = time.monotonic() + 3.0
    failures: list[BaseException] = []
    outcome: dict[str, float] = {}

    def watcher(address: str) -> None:
        while time.monotonic() < stop_at:
            with grpc.insecure_channel(address) as channel:
                request = health_pb2.HealthCheckRequest()
                watch = health_pb2_grpc.HealthStub(channel).Watch(request, timeout=1.0)
                try:
                    for _ in watch:
                        pass
                except grpc.RpcError as exc:
                    if exc.code() not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                        failures.append(exc)

    def scenario() -> None:
        checks = 0
        with run_server(config(model_dir, max_connection_age_s=0.2, grace_s=0.5)) as server:
            threads = [threading.Thread(target=watcher, args=(server.address,), daemon=True)
                       for _ in range(6)]
            for t in threads:
                t.start()
            with grpc.insecure_channel(server.address) as channel:
                check = health_pb2_grpc.HealthStub(channel).Check
                while time.monotonic() < stop_at:
                    server.health.serve(checks % 2 == 0)  # status changes: sends to every open Watch
                    try:
                        check(health_pb2.HealthCheckRequest(), timeout=2.0)
                        checks += 1
                    except grpc.RpcError as exc:
                        if exc.code() != grpc.StatusCode.UNAVAILABLE:  # UNAVAILABLE: a connection aged out
                            failures.append(exc)
                            break
                    time.sleep(0.005)
            for t in threads:
                t.join(5)
            outcome["watches_left"] = sum(t.is_alive() for t in threads)
            outcome["checks"] = checks
            started = time.monotonic()
        outcome["stop_s"] = time.monotonic() - started

    runner = threading.Thread(target=scenario, daemon=True)
    runner.start()
    runner.join(30)
    assert not runner.is_alive(), f"the server stopped answering (deadlock); so far {outcome}, {failures}"
    assert not failures, failures
    assert outcome["checks"] > 50 and outcome["watches_left"] == 0, outcome
    assert outcome["stop_s"] < 3.0, outcome
