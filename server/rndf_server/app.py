"""Assembling a server: model host, gRPC server, health, reflection, metrics.

    with run_server(ServerConfig(address="127.0.0.1:0", model_dir=path)) as server:
        channel = grpc.insecure_channel(server.address)
        ...

Start: bind and start gRPC with health NOT_SERVING (compute calls answer UNAVAILABLE) ->
load, check and warm up every model (``hosting.ModelHost``) -> health SERVING (if a model
loaded, or ``allow_no_models``). While running, the model directory is rescanned and
changes are swapped in. Stop (leaving the block, e.g. on SIGTERM): health NOT_SERVING for
``drain_notice_s`` while calls are still served, then health watches end, compute calls
get UNAVAILABLE, open streams answer what they took in and end UNAVAILABLE, in-flight
calls get ``grace_s`` to finish, then batchers drain and stop.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import grpc
import torch
from grpc_health.v1 import health, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from rndf_client._gen.rndf.v1 import rndf_service_pb2
from rndf_server.auth import BearerTokenInterceptor
from rndf_server.codec import Limits
from rndf_server.config import ServerConfig
from rndf_server.errors import StartupError
from rndf_server.health import DrainingHealthServicer
from rndf_server.hosting import ModelHost
from rndf_server.metrics import Metrics
from rndf_server.registry import ModelRegistry, resolve_device
from rndf_server.scenes import SceneLimits
from rndf_server.service import RndfServicer, ServingSet, add_to_server

__all__ = ["SERVICE_NAME", "DrainingHealthServicer", "RunningServer", "run_server"]

logger = logging.getLogger(__name__)

SERVICE_NAME = rndf_service_pb2.DESCRIPTOR.services_by_name["RndfService"].full_name  # "rndf.v1.RndfService"


@dataclass(frozen=True, eq=False)
class RunningServer:
    """A started server. ``address`` is "host:port" with the port actually bound."""

    config: ServerConfig
    port: int
    address: str
    metrics_port: int  # 0 when metrics are off
    host: ModelHost
    metrics: Metrics
    health: DrainingHealthServicer
    servicer: RndfServicer
    grpc_server: grpc.Server

    @property
    def registry(self) -> ModelRegistry:
        """The models served now (the model directory is rescanned while the server runs)."""
        return self.servicer.models.registry


def _grpc_options(config: ServerConfig) -> list[tuple[str, int]]:
    options = [
        ("grpc.max_send_message_length", config.max_message_bytes),
        ("grpc.max_receive_message_length", config.max_message_bytes),
        # a port already in use is an error, not a silent share, unless asked (--processes)
        ("grpc.so_reuseport", 1 if config.reuse_port else 0),
    ]
    if config.max_connection_age_s > 0:
        options += [
            ("grpc.max_connection_age_ms", int(config.max_connection_age_s * 1000)),
            ("grpc.max_connection_age_grace_ms", int(max(config.grace_s, 1.0) * 1000)),
        ]
    return options


def _credentials(config: ServerConfig) -> grpc.ServerCredentials | None:
    if config.tls_cert is None or config.tls_key is None:
        return None
    try:
        cert, key = config.tls_cert.read_bytes(), config.tls_key.read_bytes()
        ca = config.tls_client_ca.read_bytes() if config.tls_client_ca is not None else None
    except OSError as exc:
        raise StartupError(f"cannot read TLS files: {exc}") from exc
    return grpc.ssl_server_credentials(
        [(key, cert)], root_certificates=ca, require_client_auth=ca is not None
    )


_PORT_HINT = "; pick another with --address HOST:PORT (or RNDF_ADDRESS), e.g. --address 127.0.0.1:50052"


def _bind(server: grpc.Server, config: ServerConfig) -> int:
    credentials = _credentials(config)
    try:
        if credentials is None:
            port = server.add_insecure_port(config.address)
        else:
            port = server.add_secure_port(config.address, credentials)
    except RuntimeError as exc:
        raise StartupError(f"cannot listen on {config.address}: {exc}{_PORT_HINT}") from exc
    if port == 0:
        raise StartupError(f"cannot listen on {config.address} (is the port in use?){_PORT_HINT}")
    return port


@contextlib.contextmanager
def run_server(config: ServerConfig) -> Iterator[RunningServer]:
    """Start a server for ``config``; stop it (draining for up to ``grace_s``) on exit.

    The port is bound first (so that a port in use fails at once), with health NOT_SERVING
    and compute calls UNAVAILABLE; then the models load and are probed; then health turns
    SERVING.

    Raises:
        StartupError: no device, unreadable TLS files, port in use, no models with
            require_models, a configured default model that did not load.
    """
    started = time.monotonic()
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    device = resolve_device(config.device)
    tokens = config.tokens()
    metrics = Metrics()
    limits = Limits(
        config.max_request_samples, config.max_message_bytes, config.strict_joint_limits, config.joint_domain
    )
    try:
        scene_limits = SceneLimits(config.max_scenes, config.max_scene_points, config.scene_ttl_s,
                                   config.max_scene_ttl_s)
    except ValueError as exc:
        raise StartupError(f"scene settings: {exc}") from None
    servicer = RndfServicer(ModelRegistry({}), {}, limits, metrics, max_streams=config.resolved_max_streams,
                            scene_limits=scene_limits)
    health_servicer = DrainingHealthServicer(services=("", SERVICE_NAME))
    ready = threading.Event()

    def on_swap(serving: ServingSet) -> None:
        servicer.swap_models(serving)
        if ready.is_set():
            health_servicer.serve(bool(serving.registry) or config.allow_no_models)

    host = ModelHost(config, device, metrics, on_swap)

    interceptors = []
    if tokens:

        def rejected(method: str) -> None:
            metrics.rejected(method.rsplit("/", 1)[-1], "UNAUTHENTICATED")

        interceptors.append(BearerTokenInterceptor(tokens, on_reject=rejected))
        if config.tls_cert is None:
            logger.warning(
                "bearer tokens are checked, but over plaintext: anyone on the network path can read "
                "them; give --tls-cert and --tls-key outside a trusted network"
            )
    server = grpc.server(
        ThreadPoolExecutor(max_workers=config.grpc_threads, thread_name_prefix="rndf-grpc"),
        interceptors=interceptors,
        options=_grpc_options(config),
    )
    add_to_server(servicer, server)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    if config.reflection:
        services = (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME)
        reflection.enable_server_reflection(services, server)

    metrics_port = 0
    try:
        port = _bind(server, config)
        server.start()
        address = f"{config.host}:{port}"
        if config.metrics_port:
            try:
                metrics_port = metrics.serve(config.metrics_host, config.metrics_port)
            except OSError as exc:
                raise StartupError(f"cannot serve metrics on port {config.metrics_port}: {exc}") from exc
        serving = host.start()
        if config.require_models and not serving.registry:
            raise StartupError(f"no model loaded from {config.resolved_model_dir} and require_models is set")
        servicer.mark_ready()
        ready.set()
        health_servicer.serve(bool(servicer.models.registry) or config.allow_no_models)
        registry = servicer.models.registry
        logger.info(
            "rndf-server listening on %s (%s, %d model%s: %s; default %s; metrics %s; auth %s; "
            "reflection %s) after %.2f s",
            address,
            "TLS" if config.tls_cert else "insecure",
            len(registry),
            "" if len(registry) == 1 else "s",
            ", ".join(registry) or "none",
            registry.default_id or "none",
            f"{config.metrics_host}:{metrics_port}" if metrics_port else "off",
            f"{len(tokens)} bearer tokens" if tokens else "off",
            "on" if config.reflection else "off",
            time.monotonic() - started,
        )
        logger.debug("settings: %s", config.public_dict())
        yield RunningServer(
            config, port, address, metrics_port, host, metrics, health_servicer, servicer, server
        )
    finally:
        _shutdown(config, server, servicer, health_servicer, host, metrics)


def _shutdown(
    config: ServerConfig,
    server: grpc.Server,
    servicer: RndfServicer,
    health_servicer: DrainingHealthServicer,
    host: ModelHost,
    metrics: Metrics,
) -> None:
    """Drain: health NOT_SERVING while calls are still served (``drain_notice_s``, so that
    balancers and probes see it), then end health watches, refuse new compute calls, let open
    streams answer what they took in and end UNAVAILABLE, give in-flight calls ``grace_s``,
    and drain the batchers."""
    started = time.monotonic()
    health_servicer.enter_graceful_shutdown()
    notice = config.drain_notice_s if servicer.ready else 0.0
    logger.info("draining: health NOT_SERVING; %.1f s notice, then up to %.1f s for in-flight calls",
                notice, config.grace_s)
    time.sleep(notice)
    health_servicer.end_watches()
    servicer.start_draining()
    server.stop(config.grace_s).wait()
    host.stop(timeout=max(config.grace_s - (time.monotonic() - started), 0.1))
    metrics.close()
    logger.info("stopped after draining for %.2f s", time.monotonic() - started)
