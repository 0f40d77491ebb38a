"""``rndf-loadtest``: drive an rndf server with Distance calls and report throughput and latency.

    rndf-loadtest --address localhost:50051 --concurrency 8 --duration 30 \\
        --configs 16 --points 256 --mode cloud --json report.json

C threads share one `DistanceClient`. Closed loop by default: each thread sends
its next request when the previous one is answered. With ``--rate R`` the load
is open loop: request i is due at ``start + i / R`` whatever the answers, and
its latency counts from when it was due, so a server that falls behind shows it
(no coordinated omission) as long as C threads are enough to keep up with R.

The run stops by itself after ``--duration`` seconds or ``--requests``
requests, whichever comes first (10 s if neither is given); ``--warmup``
seconds run before and are not counted. Requests are built from a small pool
of random configurations within the model's joint limits and random points in
a 2 m box around the robot's base. Samples per request: B paired, B * N cloud.

Exit status: 0 when at least one request succeeded, 1 when none did (or the
model could not be described), 2 bad usage.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from rndf_client import _cli
from rndf_client._client import DistanceClient
from rndf_client._errors import RndfError
from rndf_client._results import PointMode

PROG = "rndf-loadtest"
POOL_SIZE = 16  # distinct requests cycled through


@dataclass(frozen=True)
class LoadSpec:
    """One load test's settings, saved in the report."""

    concurrency: int  # worker threads
    duration_s: float | None  # stop after this long (measured phase), or None
    requests: int | None  # stop after this many requests (measured phase), or None
    rate: float | None  # open-loop requests per second, or None for closed loop
    warmup_s: float  # unmeasured run before
    configs: int  # B per request
    points: int  # N per request in cloud mode (paired: one per configuration)
    mode: PointMode
    jacobian: bool
    timeout_s: float | None  # deadline per call

    @property
    def samples_per_request(self) -> int:
        return self.configs * (self.points if self.mode == "cloud" else 1)


class _Recorder:
    """Latencies of successful calls and error counts by status, shared by the workers."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.latencies_s: list[float] = []
        self.errors: Counter[str] = Counter()

    def ok(self, latency_s: float) -> None:
        with self._lock:
            self.latencies_s.append(latency_s)

    def error(self, code: str) -> None:
        with self._lock:
            self.errors[code] += 1

    @property
    def completed(self) -> int:
        return len(self.latencies_s) + sum(self.errors.values())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Load-test an rndf server with Distance calls.",
        epilog="exit status: 0 some requests succeeded, 1 none did, 2 bad usage",
    )
    _cli.add_connection_arguments(parser, default_attempts=1)
    parser.add_argument("--concurrency", "-c", type=int, default=4, metavar="C", help="threads (default 4)")
    parser.add_argument("--duration", type=float, metavar="S", help="seconds to measure (default 10)")
    parser.add_argument("--requests", "-n", type=int, metavar="N", help="requests to measure")
    parser.add_argument("--rate", type=float, metavar="R", help="open loop: requests per second")
    parser.add_argument("--warmup", type=float, default=0.0, metavar="S", help="unmeasured seconds first")
    parser.add_argument(
        "--configs", "-B", type=int, default=16, metavar="B", help="configurations per request"
    )
    parser.add_argument(
        "--points", "-N", type=int, default=64, metavar="N", help="points per request (cloud)"
    )
    parser.add_argument("--mode", choices=("paired", "cloud"), default="cloud", help="default cloud")
    parser.add_argument("--jacobian", action="store_true", help="also ask for dd/dq")
    parser.add_argument("--joints", type=int, metavar="M", help="m, if the model cannot be described")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random requests")
    parser.add_argument("--json", metavar="FILE", help="also write the report as JSON ('-': to stdout only)")
    parser.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    return parser


def _check(args: argparse.Namespace) -> LoadSpec:
    positive = {"--concurrency": args.concurrency, "--configs": args.configs, "--points": args.points}
    for flag, value in positive.items():
        if value < 1:
            raise ValueError(f"{flag}: must be >= 1, got {value}")
    for flag, value in {"--duration": args.duration, "--rate": args.rate}.items():
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flag}: must be > 0, got {value}")
    if args.requests is not None and args.requests < 1:
        raise ValueError(f"--requests: must be >= 1, got {args.requests}")
    if not (math.isfinite(args.warmup) and args.warmup >= 0):
        raise ValueError(f"--warmup: must be >= 0, got {args.warmup}")
    duration = args.duration if args.duration is not None or args.requests is not None else 10.0
    return LoadSpec(
        concurrency=args.concurrency,
        duration_s=duration,
        requests=args.requests,
        rate=args.rate,
        warmup_s=args.warmup,
        configs=args.configs,
        points=args.points,
        mode=args.mode,
        jacobian=args.jacobian,
        timeout_s=args.timeout,
    )


def make_pool(
    limits: np.ndarray, spec: LoadSpec, seed: int, size: int = POOL_SIZE
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``size`` random (q ``(B, m)``, points ``(B or N, 3)``) float32 pairs.

    q is uniform within ``limits`` ``(m, 2)`` (±pi where a joint has none); points
    are uniform in a 2 m box centred 0.5 m above the base.
    """
    rng = np.random.default_rng(seed)
    lower = np.where(np.isfinite(limits[:, 0]), limits[:, 0], -np.pi)
    upper = np.where(np.isfinite(limits[:, 1]), limits[:, 1], np.pi)
    num_points = spec.points if spec.mode == "cloud" else spec.configs
    return [
        (
            rng.uniform(lower, upper, (spec.configs, len(lower))).astype(np.float32),
            (rng.uniform(-1.0, 1.0, (num_points, 3)) + [0.0, 0.0, 0.5]).astype(np.float32),
        )
        for _ in range(size)
    ]


def run_load(
    client: DistanceClient,
    spec: LoadSpec,
    pool: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    progress: TextIO | None = None,
) -> dict[str, Any]:
    """Warm up, then measure; returns the report (see `format_report` for its fields)."""
    if spec.warmup_s > 0:
        _phase(client, spec, pool, _Recorder(), spec.warmup_s, None, "warmup", progress)
    recorder = _Recorder()
    elapsed = _phase(client, spec, pool, recorder, spec.duration_s, spec.requests, "measure", progress)
    return _report(spec, recorder, elapsed)


def _phase(
    client: DistanceClient,
    spec: LoadSpec,
    pool: Sequence[tuple[np.ndarray, np.ndarray]],
    recorder: _Recorder,
    duration_s: float | None,
    requests: int | None,
    label: str,
    progress: TextIO | None,
) -> float:
    """Run the workers until ``duration_s`` or ``requests`` is reached; returns seconds taken."""
    lock = threading.Lock()
    issued = 0
    running = spec.concurrency
    stop = threading.Event()  # set by Ctrl-C: workers stop after their call in flight
    all_done = threading.Event()
    finished = [0.0]  # when the last worker ended
    start = time.perf_counter()
    end = math.inf if duration_s is None else start + duration_s

    def claim() -> tuple[int, float] | None:
        """The next request's number and the time it is due, or None when the phase is over."""
        nonlocal issued
        with lock:
            if stop.is_set() or (requests is not None and issued >= requests):
                return None
            index = issued
            issued += 1
        due = start + index / spec.rate if spec.rate else time.perf_counter()
        return None if due >= end else (index, due)

    def worker() -> None:
        nonlocal running
        while (claimed := claim()) is not None:
            index, due = claimed
            if stop.wait(max(0.0, due - time.perf_counter())):  # open loop: wait until due
                break
            q, points = pool[index % len(pool)]
            try:
                client.distance(q, points, mode=spec.mode, jacobian=spec.jacobian, timeout=spec.timeout_s)
            except RndfError as exc:
                recorder.error(exc.code.name)
            else:
                recorder.ok(time.perf_counter() - due)
        with lock:
            running -= 1
            if running == 0:
                finished[0] = time.perf_counter()
                all_done.set()

    threads = [
        threading.Thread(target=worker, name=f"rndf-load-{i}", daemon=True) for i in range(spec.concurrency)
    ]
    for thread in threads:
        thread.start()
    try:
        while not all_done.wait(0.25):
            if progress is not None:
                _tick(progress, label, time.perf_counter() - start, duration_s, recorder)
    except KeyboardInterrupt:  # stop early, still report what was measured
        stop.set()
        all_done.wait()
    elapsed = finished[0] - start
    if progress is not None:
        _tick(progress, label, elapsed, duration_s, recorder)
        progress.write("\n")
        progress.flush()
    return elapsed


def _tick(out: TextIO, label: str, elapsed: float, duration: float | None, recorder: _Recorder) -> None:
    total = f"/{duration:.0f}" if duration is not None else ""
    errors = sum(recorder.errors.values())
    rate = recorder.completed / elapsed if elapsed > 0 else 0.0
    out.write(
        f"\r{PROG} {label}: {elapsed:5.1f}{total} s  {recorder.completed} requests  "
        f"{rate:8.1f} req/s  {errors} errors "
    )
    out.flush()


def _report(spec: LoadSpec, recorder: _Recorder, elapsed: float) -> dict[str, Any]:
    ok = len(recorder.latencies_s)
    latency_ms: dict[str, float | None] = dict.fromkeys(("p50", "p90", "p99", "max", "mean"))
    if ok:
        ms = np.asarray(recorder.latencies_s) * 1000.0
        p50, p90, p99 = np.percentile(ms, [50, 90, 99])
        latency_ms = {"p50": p50, "p90": p90, "p99": p99, "max": ms.max(), "mean": ms.mean()}
    seconds = max(elapsed, 1e-9)
    return _cli.jsonable_object(
        {
            "spec": asdict(spec),
            "duration_s": elapsed,
            "requests": recorder.completed,
            "ok": ok,
            "errors": dict(sorted(recorder.errors.items())),
            "requests_per_s": recorder.completed / seconds,
            "ok_requests_per_s": ok / seconds,
            "samples_per_request": spec.samples_per_request,
            "samples_per_s": ok * spec.samples_per_request / seconds,
            "latency_ms": {k: None if v is None else float(v) for k, v in latency_ms.items()},
        }
    )


def format_report(report: dict[str, Any]) -> str:
    """The report as text.

    Fields: ``spec`` (the `LoadSpec`), ``duration_s``, ``requests`` (completed,
    errors included), ``ok``, ``errors`` (count by status name),
    ``requests_per_s``, ``ok_requests_per_s``, ``samples_per_request``,
    ``samples_per_s`` (of successful requests), ``latency_ms`` (p50, p90, p99,
    max, mean of successful requests; from when each was due under ``--rate``).
    """
    spec = report["spec"]
    loop = f"open loop at {spec['rate']:g} req/s" if spec["rate"] else "closed loop"
    shape = f"B={spec['configs']}" + (f" N={spec['points']}" if spec["mode"] == "cloud" else "")
    lat = report["latency_ms"]
    lines = [
        f"{report['requests']} requests in {report['duration_s']:.2f} s: {spec['concurrency']} threads, "
        f"{loop}, {spec['mode']} {shape}{' +jacobian' if spec['jacobian'] else ''}",
        f"  throughput  {report['requests_per_s']:.1f} req/s ({report['ok_requests_per_s']:.1f} ok), "
        f"{report['samples_per_s']:,.0f} samples/s",
    ]
    if report["ok"]:
        lines.append(
            "  latency ms  "
            + "  ".join(f"{k} {lat[k]:.2f}" for k in ("p50", "p90", "p99", "max"))
            + f"  (mean {lat['mean']:.2f})"
        )
    errors = ", ".join(f"{code} {n}" for code, n in report["errors"].items()) or "none"
    lines.append(f"  errors      {errors}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``rndf-loadtest``; returns the exit status."""
    args = _cli.parse(build_parser(), argv)
    if isinstance(args, int):
        return args
    try:
        spec = _check(args)
        client = _cli.client_from_args(args)
    except (ValueError, OSError) as exc:
        return _cli.report_usage_error(PROG, exc)
    with client:
        try:
            model = client.get_model()
            limits = model.joint_limits
        except RndfError as exc:
            if args.joints is None:
                return _cli.report_server_error(PROG, exc)
            limits = np.tile([-np.pi, np.pi], (args.joints, 1))
        if args.joints is not None and args.joints != limits.shape[0]:
            limits = np.tile([-np.pi, np.pi], (args.joints, 1))
        pool = make_pool(limits, spec, args.seed)
        show = not args.no_progress and sys.stderr.isatty()
        report = run_load(client, spec, pool, progress=sys.stderr if show else None)
    if args.json == "-":
        print(json.dumps(report, indent=2))
    else:
        print(format_report(report))
        if args.json:
            Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return _cli.EXIT_OK if report["ok"] else _cli.EXIT_SERVER_ERROR


if __name__ == "__main__":
    sys.exit(main())
