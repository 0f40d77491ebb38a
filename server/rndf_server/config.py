"""Server settings: one frozen dataclass, filled from CLI flags, then RNDF_* environment
variables, then the defaults below.

Every field ``some_name`` has the flag ``--some-name`` and the variable
``RNDF_SOME_NAME``; a flag beats the variable, which beats the default. Bearer tokens
have no flag (a flag would show in ``ps``): ``RNDF_AUTH_TOKENS`` (comma-separated) or a
file of one token per line (``--auth-token-file``).

    >>> config = config_from_args(["--address", "0.0.0.0:50051"], environ={})
    >>> config.max_batch_samples
    65536
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rndf.bundled import bundled_model_dir
from rndf_server.errors import StartupError

__all__ = ["ServerConfig", "build_parser", "bundled_model_dir", "config_from_args"]

_ENV_PREFIX = "RNDF_"
# The bundled models' default: K=64 is as accurate as K=128 on the held-out set and about
# twice as fast (docs/models/README.md, docs/bench); K=128 stays one model_id away.
BUNDLED_DEFAULT_MODEL = "iiwa-rndf-k64"


def _opt(default: Any, help_text: str, **kwargs: Any) -> Any:
    """A dataclass field with its default and the help its flag shows."""
    return field(default=default, metadata=_help(help_text), **kwargs)


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass(frozen=True)
class ServerConfig:
    """Everything ``run_server`` needs. Sizes count samples: one (q, point) pair is one
    sample, so a paired request has B samples and a cloud or collision request B * N."""

    # --- network
    address: str = _opt("127.0.0.1:50051", "host:port to listen on; port 0 picks a free port")
    grpc_threads: int = _opt(
        64,
        "gRPC handler threads; they only decode, wait and encode, and "
        "each open StreamDistance call holds one",
    )
    max_message_bytes: int = _opt(
        64 * 2**20,
        "largest request or response message, both ways (gRPC's default of 4 MiB holds only ~130k points)",
    )
    processes: int = _opt(
        1,
        "server processes sharing the address (SO_REUSEPORT), each with its own copy of the models; "
        "the kernel gives each new connection to one of them, so a client reaches several only "
        "through several connections, and a planning scene lives in the process that registered it; "
        "metrics of all of them on the one --metrics-port. 1 = this process serves",
    )
    reuse_port: bool = _opt(
        False,
        "let other processes bind the same port (SO_REUSEPORT); set by --processes for its "
        "workers. Off: a port in use is an error, not a silent share",
    )
    max_connection_age_s: float = _opt(
        300.0, "close connections after this long so that clients re-resolve and rebalance; 0 = never"
    )
    # --- models
    model_dir: Path | None = field(
        default=None,
        metadata=_help(
            "directory of *.safetensors checkpoints; default: the models bundled in the rndf package"
        ),
    )
    default_model: str = _opt(
        "",
        f"model used when a request leaves model_id empty; default: {BUNDLED_DEFAULT_MODEL} "
        "when serving the bundled models, else the first model by id",
    )
    require_models: bool = _opt(False, "fail to start unless at least one model loads")
    device: str = _opt("auto", "auto | cpu | cuda | cuda:N (auto: cuda when available)")
    torch_threads: int = _opt(
        0,
        "torch intra-op threads; 0 = torch's default (all cores). Set it "
        "when several servers share a machine",
    )
    # --- batching and limits (always on)
    max_batch_samples: int = _opt(65536, "samples per forward pass; a batch closes when full")
    max_delay_us: int = _opt(
        0,
        "how long a batch waits for more requests after its first arrives, microseconds; "
        "0 (greedy): a pass takes whatever is queued when the model's worker is free, so a "
        "lone request never waits and requests that arrive during a pass share the next",
    )
    compute_path: str = _opt(
        "fast",
        "fast | eager. fast: RNDF models through rndf.fast (stacked heads, derivatives by a "
        "hand-written reverse pass; values by the C kernel of rndf.native where a C compiler is "
        "found (RNDF_NATIVE=0 turns it off); the same answers within float32 rounding; on CPU a pass is "
        "shared by compute-workers threads), the baselines "
        "eagerly; eager: every model through the plain PyTorch network (the reference)",
    )
    compute_workers: int = _opt(
        0,
        "fast path on CPU: threads that share a pass (the C kernel's blocks, or the torch "
        "path's chunks, each with one torch thread); 0 = as many as torch threads; 1 = one "
        "thread (the torch path's ops then use torch's intra-op threads)",
    )
    chunk_samples: int = _opt(
        0,
        "samples per network call inside a pass; 0 = auto (CPU, where small chunks stay in "
        "cache: 512 per thread fast, 8192 eager; CUDA: the whole pass)",
    )
    jacobian_chunk_samples: int = _opt(
        0,
        "the same for derivative passes, which hold several times "
        "the activations; 0 = auto (CPU: 32768 / K per thread fast, 512 at K=64, and 2048 "
        "eager; CUDA: 65536 fast, 16384 eager)",
    )
    far_field: bool = _opt(
        False,
        "answer points beyond a plain model's trained box by its links' bounding spheres from 5 cm "
        "beyond it (rndf.bounded; tighter than the box bound, both lower bounds of the truth). Off: "
        "the box bound there, whose cost is a few numpy operations, where the spheres' kinematics "
        "cost about 1 ms a pass on a 2-core CPU, most of a small request's time whenever one of its "
        "points lies beyond the box (an arm's box is its workspace: few do). A composite's parts "
        "always answer by their spheres",
    )
    max_queue_samples: int = _opt(4 * 2**20, "samples waiting per model before RESOURCE_EXHAUSTED")
    max_queue_requests: int = _opt(4096, "requests waiting per model before RESOURCE_EXHAUSTED")
    max_request_samples: int = _opt(2**20, "largest request, samples (B or B * N)")
    strict_joint_limits: bool = _opt(
        False, "reject every q outside the joint limits, whatever the request's strict_joint_limits says"
    )
    joint_domain: str = _opt(
        "refuse",
        "refuse | clamp: what happens to a q beyond the range the model was trained on (its joint "
        "limits widened by the training margin), where the network extrapolates without bound. "
        "refuse: INVALID_ARGUMENT naming the joint, its value and the range; clamp: clamp q into "
        "the range and set the response's q_clamped",
    )
    max_streams: int = _opt(
        0,
        "open StreamDistance calls at most; one more is refused with RESOURCE_EXHAUSTED, so "
        "that streams never hold the threads that unary calls and health checks need; "
        "0 = grpc_threads / 2",
    )
    max_scenes: int = _opt(
        64,
        "planning scenes (RegisterScene) held at most, every token's together; one more is "
        "refused with RESOURCE_EXHAUSTED. Scenes live in this process's memory only",
    )
    max_scene_points: int = _opt(200_000, "points per planning scene at most (with primitives' points)")
    scene_ttl_s: float = _opt(600.0, "a planning scene's lifetime when RegisterScene leaves ttl_s 0")
    max_scene_ttl_s: float = _opt(86_400.0, "the longest lifetime a planning scene may ask for")
    # --- lifecycle
    grace_s: float = _opt(
        10.0,
        "on SIGTERM, how long in-flight requests get to finish "
        "(keep it under Kubernetes' terminationGracePeriodSeconds, 30 s)",
    )
    drain_notice_s: float = _opt(
        1.0,
        "on SIGTERM, how long health answers NOT_SERVING while calls are still served, so that "
        "load balancers and readiness probes take the replica out before it stops accepting "
        "calls (set it to the probe period)",
    )
    model_poll_s: float = _opt(
        2.0,
        "how often the model directory is rescanned: a new or changed checkpoint is loaded and "
        "swapped in (the old version serves until the new one has loaded and passed its checks), "
        "a removed one is unloaded once its queued requests are answered; 0 = never",
    )
    allow_no_models: bool = _opt(
        False,
        "report SERVING even when no model is loaded (by default health stays NOT_SERVING "
        "until a model loads)",
    )
    # --- observability
    metrics_port: int = _opt(
        0,
        "Prometheus /metrics port; 0 = off. Off by default: 9090 is "
        "Prometheus' own port, and several servers per machine would "
        "collide on any fixed default",
    )
    metrics_host: str = _opt(
        "127.0.0.1",
        "metrics bind address; loopback by default, since /metrics is plain HTTP without auth "
        "(0.0.0.0 exposes it to the network, e.g. for a Prometheus in the same pod network)",
    )
    reflection: bool = _opt(True, "serve gRPC server reflection (for grpcurl and other generic clients)")
    log_format: str = _opt("text", "text | json (one JSON object per line)")
    log_level: str = _opt("INFO", "DEBUG | INFO | WARNING | ERROR")
    # --- security
    tls_cert: Path | None = field(
        default=None, metadata=_help("PEM certificate chain; with --tls-key enables TLS")
    )
    tls_key: Path | None = field(default=None, metadata=_help("PEM private key of --tls-cert"))
    tls_client_ca: Path | None = field(
        default=None,
        metadata=_help("PEM CA bundle; when set, clients must present a certificate it signed (mTLS)"),
    )
    auth_token_file: Path | None = field(
        default=None, metadata=_help("file of accepted bearer tokens, one per line")
    )
    auth_tokens: tuple[str, ...] = field(
        default=(),
        metadata=_help("accepted bearer tokens (RNDF_AUTH_TOKENS, comma-separated; no flag)"),
        repr=False,
    )

    def __post_init__(self) -> None:
        positive = (
            "grpc_threads",
            "processes",
            "max_message_bytes",
            "max_batch_samples",
            "max_queue_samples",
            "max_queue_requests",
            "max_request_samples",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise StartupError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "max_delay_us",
            "torch_threads",
            "compute_workers",
            "chunk_samples",
            "jacobian_chunk_samples",
            "grace_s",
            "max_connection_age_s",
            "max_streams",
            "max_scenes",
            "max_scene_points",
            "scene_ttl_s",
            "max_scene_ttl_s",
            "drain_notice_s",
            "model_poll_s",
        ):
            if getattr(self, name) < 0:
                raise StartupError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.metrics_port <= 65535:
            raise StartupError(f"metrics_port must be in [0, 65535], got {self.metrics_port}")
        if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", self.device):
            raise StartupError(f"device must be auto, cpu, cuda or cuda:N, got {self.device!r}")
        if self.max_streams and self.max_streams > self.grpc_threads - 4:
            raise StartupError(
                f"max_streams ({self.max_streams}) must leave at least 4 of the grpc_threads "
                f"({self.grpc_threads}) to unary calls and health checks"
            )
        if self.joint_domain not in ("refuse", "clamp"):
            raise StartupError(f"joint_domain must be refuse or clamp, got {self.joint_domain!r}")
        if self.compute_path not in ("fast", "eager"):
            raise StartupError(f"compute_path must be fast or eager, got {self.compute_path!r}")
        if self.log_format not in ("text", "json"):
            raise StartupError(f"log_format must be text or json, got {self.log_format!r}")
        if self.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise StartupError(f"log_level must be DEBUG, INFO, WARNING or ERROR, got {self.log_level!r}")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise StartupError("tls_cert and tls_key must be given together")
        if self.tls_client_ca is not None and self.tls_cert is None:
            raise StartupError("tls_client_ca (mTLS) needs tls_cert and tls_key")
        if any(not t or any(c.isspace() for c in t) for t in self.auth_tokens):
            raise StartupError("auth tokens must be non-empty and contain no whitespace")

    @property
    def host(self) -> str:
        """The host part of ``address`` (brackets of an IPv6 literal kept)."""
        return self.address.rsplit(":", 1)[0]

    @property
    def resolved_max_streams(self) -> int:
        """``max_streams``, or half the gRPC threads (at least 1) for 0."""
        return self.max_streams or max(self.grpc_threads // 2, 1)

    @property
    def resolved_model_dir(self) -> Path:
        return self.model_dir if self.model_dir is not None else bundled_model_dir()

    @property
    def resolved_default_model(self) -> str:
        """``default_model``; else, for the bundled models, BUNDLED_DEFAULT_MODEL where it
        is installed; else "" (the registry takes the first model by id)."""
        if self.default_model or self.model_dir is not None:
            return self.default_model
        installed = (bundled_model_dir() / f"{BUNDLED_DEFAULT_MODEL}.safetensors").is_file()
        return BUNDLED_DEFAULT_MODEL if installed else ""

    def tokens(self) -> frozenset[str]:
        """Accepted bearer tokens: ``auth_tokens`` plus the lines of ``auth_token_file``."""
        tokens = set(self.auth_tokens)
        if self.auth_token_file is not None:
            try:
                text = self.auth_token_file.read_text()
            except OSError as exc:
                raise StartupError(f"cannot read auth_token_file {self.auth_token_file}: {exc}") from exc
            lines = [line.strip() for line in text.splitlines()]
            tokens.update(line for line in lines if line and not line.startswith("#"))
            if not tokens:
                raise StartupError(f"auth_token_file {self.auth_token_file} holds no token")
        return frozenset(tokens)

    def public_dict(self) -> dict[str, Any]:
        """Every setting, JSON-safe, tokens left out (for the startup log)."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "auth_tokens":
                out[f.name] = f"<{len(self.auth_tokens)} tokens>"
                continue
            value = getattr(self, f.name)
            out[f.name] = str(value) if isinstance(value, Path) else value
        return out


# ---------------------------------------------------------------------------------------
# Flags and environment variables


def _base_type(hint: Any) -> type:
    """``int`` for ``int``, ``Path`` for ``Path | None``, ``tuple`` for ``tuple[str, ...]``."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = args[0]
    return typing.get_origin(hint) or hint


def _parse_bool(text: str, name: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off", ""):
        return False
    raise StartupError(f"{name} must be a boolean (1/0, true/false), got {text!r}")


def _from_env(name: str, kind: type, text: str) -> Any:
    env = _ENV_PREFIX + name.upper()
    if kind is bool:
        return _parse_bool(text, env)
    if kind is tuple:
        return tuple(t.strip() for t in text.split(",") if t.strip())
    if kind is Path:
        return Path(text) if text else None
    try:
        return kind(text)
    except ValueError as exc:
        raise StartupError(f"{env} must be {kind.__name__}, got {text!r}") from exc


def build_parser() -> argparse.ArgumentParser:
    """The ``rndf-server`` argument parser: one flag per ServerConfig field but auth_tokens.

    Flags have no argparse defaults (they are None when not given), so that
    ``config_from_args`` can tell a flag from an environment variable.
    """
    parser = argparse.ArgumentParser(
        prog="rndf-server",
        description="Serve robot neural distance functions over gRPC (rndf.v1.RndfService). "
        f"Every flag --some-name can also be set as {_ENV_PREFIX}SOME_NAME.",
    )
    hints = typing.get_type_hints(ServerConfig)
    for f in dataclasses.fields(ServerConfig):
        if f.name == "auth_tokens":
            continue
        kind = _base_type(hints[f.name])
        flag = "--" + f.name.replace("_", "-")
        default = "bundled rndf/models" if f.name == "model_dir" else f.default
        help_text = f"{f.metadata['help']} (default: {default}; env {_ENV_PREFIX}{f.name.upper()})"
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        else:
            parser.add_argument(flag, type=kind, default=None, help=help_text, metavar=f.name.upper())
    return parser


def config_from_args(
    argv: Sequence[str] | None = None, environ: Mapping[str, str] | None = None
) -> ServerConfig:
    """Parse ``argv`` (default sys.argv[1:]) over ``environ`` (default os.environ).

    Raises:
        SystemExit: bad flags (argparse's usage error, exit code 2).
        StartupError: a bad environment variable or an inconsistent combination.
    """
    environ = os.environ if environ is None else environ
    args = vars(build_parser().parse_args(argv))
    hints = typing.get_type_hints(ServerConfig)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(ServerConfig):
        env_text = environ.get(_ENV_PREFIX + f.name.upper())
        if args.get(f.name) is not None:
            values[f.name] = args[f.name]
        elif env_text is not None:
            values[f.name] = _from_env(f.name, _base_type(hints[f.name]), env_text)
    return ServerConfig(**values)
