"""Assembling a server: registry, batchers, gRPC server, health, reflection, metrics.

    with run_server(ServerConfig(address="127.0.0.1:0", model_dir=path)) as server:
        channel = grpc.insecure_channel(server.address)
        ...

Start: load models -> start batchers -> bind and start gRPC with health NOT_SERVING (compute
calls answer UNAVAILABLE) -> warm every model up with one small forward and Jacobian ->
health SERVING. Stop (leaving the block, e.g. on SIGTERM): health NOT_SERVING, compute
calls UNAVAILABLE, open streams finish their queries and end, in-flight calls get
``grace_s`` to finish, then batchers drain and stop.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from rndf_client._gen.rndf.v1 import rndf_service_pb2, rndf_service_pb2_grpc
from rndf_server import compute
from rndf_server.auth import BearerTokenInterceptor
from rndf_server.batcher import Batcher
from rndf_server.codec import Limits
from rndf_server.config import ServerConfig
from rndf_server.errors import StartupError
from rndf_server.metrics import Metrics
from rndf_server.registry import ModelRegistry, ServedModel, resolve_device
from rndf_server.service import RndfServicer

__all__ = ["SERVICE_NAME", "RunningServer", "run_server"]

logger = logging.getLogger(__name__)

SERVICE_NAME = rndf_service_pb2.DESCRIPTOR.services_by_name["RndfService"].full_name  # "rndf.v1.RndfService"


@dataclass(frozen=True, eq=False)
class RunningServer:
    """A started server. ``address`` is "host:port" with the port actually bound."""

    config: ServerConfig
    port: int
    address: str
    metrics_port: int  # 0 when metrics are off
    registry: ModelRegistry
    metrics: Metrics
    health: health.HealthServicer
    servicer: RndfServicer
    grpc_server: grpc.Server


def _grpc_options(config: ServerConfig) -> list[tuple[str, int]]:
    options = [
        ("grpc.max_send_message_length", config.max_message_bytes),
        ("grpc.max_receive_message_length", config.max_message_bytes),
        ("grpc.so_reuseport", 0),  # a port already in use is an error, not a silent share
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


def _bind(server: grpc.Server, config: ServerConfig) -> int:
    credentials = _credentials(config)
    try:
        if credentials is None:
            port = server.add_insecure_port(config.address)
        else:
            port = server.add_secure_port(config.address, credentials)
    except RuntimeError as exc:
        raise StartupError(f"cannot listen on {config.address}: {exc}") from exc
    if port == 0:
        raise StartupError(f"cannot listen on {config.address}")
    return port


def _warm_up(model: ServedModel, evaluator: compute.Evaluator) -> None:
    """One small forward and one Jacobian, so that the first request pays no lazy setup."""
    q = torch.zeros(2, model.n_joints, device=model.device)
    p = torch.full((2, 3), 0.5, device=model.device)
    work = compute.DistanceWork(q, p, n_links=model.n_links, cloud=False, jacobian=True, point_gradient=True)
    for kind in (compute.Kind(False, False), work.kind):
        outputs = evaluator(kind, *work.inputs(0, 2))
        if not bool(torch.isfinite(outputs.d).all()):
            raise StartupError(f"model {model.id} gives non-finite distances at q = 0")


@contextlib.contextmanager
def run_server(config: ServerConfig) -> Iterator[RunningServer]:
    """Start a server for ``config``; stop it (draining for up to ``grace_s``) on exit.

    Raises:
        StartupError: no device, unreadable TLS files, port in use, no models with
            require_models, duplicate model ids, a model that fails to warm up.
    """
    started = time.monotonic()
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    device = resolve_device(config.device)
    registry = ModelRegistry.load(
        config.resolved_model_dir, device=device, default_id=config.resolved_default_model
    )
    if config.require_models and not registry:
        raise StartupError(f"no model loaded from {config.resolved_model_dir} and require_models is set")

    tokens = config.tokens()
    metrics = Metrics()
    evaluators, batchers = {}, {}
    for model_id, model in registry.items():
        metrics.model_loaded(model_id, model.version)
        observer = metrics.observer(model_id)  # the model's metric series, for evaluator and batcher
        evaluators[model_id] = compute.Evaluator(
            model.network,
            chunk_samples=config.chunk_samples,
            jacobian_chunk_samples=config.jacobian_chunk_samples,
            compute_path=config.compute_path,
            workers=config.compute_workers,
            domain=model.checkpoint.domain,
            on_beyond_box=observer.beyond_box,
        )
        logger.info(
            "model %s: %s compute path (kernel: %s), %d worker thread(s), chunks of %d "
            "(derivatives %d) samples; %s",
            model_id,
            evaluators[model_id].compute_path,
            evaluators[model_id].values_kernel,
            evaluators[model_id].workers,
            evaluators[model_id].chunk_samples,
            evaluators[model_id].jacobian_chunk_samples,
            _describe_box(model.checkpoint.domain),
        )
        batchers[model_id] = Batcher(
            model_id,
            evaluators[model_id],
            max_batch_samples=config.max_batch_samples,
            max_delay_s=config.max_delay_us * 1e-6,
            max_queue_samples=config.max_queue_samples,
            max_queue_requests=config.max_queue_requests,
            observer=observer,
            intra_op_threads=evaluators[model_id].caller_intra_op_threads,
        ).start()
    limits = Limits(config.max_request_samples, config.max_message_bytes, config.strict_joint_limits)
    servicer = RndfServicer(registry, batchers, limits, metrics)

    interceptors = []
    if tokens:

        def rejected(method: str) -> None:
            metrics.rejected(method.rsplit("/", 1)[-1], "UNAUTHENTICATED")

        interceptors.append(BearerTokenInterceptor(tokens, on_reject=rejected))
    server = grpc.server(
        ThreadPoolExecutor(max_workers=config.grpc_threads, thread_name_prefix="rndf-grpc"),
        interceptors=interceptors,
        options=_grpc_options(config),
    )
    rndf_service_pb2_grpc.add_RndfServiceServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)

    metrics_port = 0
    try:
        port = _bind(server, config)
        server.start()
        address = f"{config.host}:{port}"
        if config.metrics_port:
            try:
                metrics_port = metrics.serve(
                    config.metrics_host or config.host.strip("[]"), config.metrics_port
                )
            except OSError as exc:
                raise StartupError(f"cannot serve metrics on port {config.metrics_port}: {exc}") from exc
        for model_id, model in registry.items():
            _warm_up(model, evaluators[model_id])
        servicer.mark_ready()
        for name in ("", SERVICE_NAME):
            health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
        logger.info(
            "rndf-server listening on %s (%s, %d model%s: %s; default %s; metrics %s; auth %s) after %.2f s",
            address,
            "TLS" if config.tls_cert else "insecure",
            len(registry),
            "" if len(registry) == 1 else "s",
            ", ".join(registry) or "none",
            registry.default_id or "none",
            f"port {metrics_port}" if metrics_port else "off",
            f"{len(tokens)} bearer tokens" if tokens else "off",
            time.monotonic() - started,
        )
        logger.debug("settings: %s", config.public_dict())
        yield RunningServer(
            config, port, address, metrics_port, registry, metrics, health_servicer, servicer, server
        )
    finally:
        _shutdown(config, server, servicer, health_servicer, batchers, metrics)


def _shutdown(
    config: ServerConfig,
    server: grpc.Server,
    servicer: RndfServicer,
    health_servicer: health.HealthServicer,
    batchers: dict[str, Batcher],
    metrics: Metrics,
) -> None:
    started = time.monotonic()
    logger.info("draining: health NOT_SERVING, up to %.1f s for in-flight calls", config.grace_s)
    health_servicer.enter_graceful_shutdown()
    servicer.start_draining()
    server.stop(config.grace_s).wait()
    for batcher in batchers.values():
        if not batcher.stop(timeout=max(config.grace_s - (time.monotonic() - started), 0.1)):
            logger.warning("batcher %s did not stop in time", batcher.name)
    metrics.close()
    logger.info("stopped after draining for %.2f s", time.monotonic() - started)


def _describe_box(domain) -> str:
    """For the start-up log: what the server does with points beyond a model's trained box."""
    if domain is None:
        return "no trained box recorded: every point evaluated by the network"
    box = " x ".join(f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(domain.lower, domain.upper, strict=True))
    return f"points beyond the trained box {box} m answered by its bound (rndf.domain)"
