"""Prometheus metrics, on their own HTTP port, in a registry private to one server (so that
tests can run several servers in one process).

    rndf_requests_total{method,code}    RPCs (and stream queries) by final status
    rndf_request_seconds{method}        handling time, decode to encode (histogram)
    rndf_queue_seconds{model}           wait from submit until compute starts (histogram)
    rndf_batch_size{model}              samples per forward pass (histogram)
    rndf_samples_total{model}           samples computed
    rndf_beyond_box_samples_total{model} samples whose point lay beyond the model's trained
                                        box, answered by rndf.domain's bound
    rndf_nonfinite_samples_total{model} samples whose outputs were NaN or inf: their pass
                                        was refused (INTERNAL), never answered
    rndf_queue_samples{model}           samples waiting now (gauge)
    rndf_model_info{model,version}      1 per loaded model

Under ``rndf-server --processes N`` every worker writes these to files (prometheus_client's
multiprocess mode) and the supervisor serves their sum (``rndf_server.processes``).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

from rndf_server.logs import log_every

__all__ = ["Metrics"]

logger = logging.getLogger(__name__)

_LATENCY_BUCKETS = (0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
_BATCH_BUCKETS = tuple(float(4**i) for i in range(10))  # 1 .. 262144 samples


class Metrics:
    """The server's metrics; ``serve(host, port)`` exposes them at http://host:port/metrics."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "rndf_requests_total",
            "RPCs and stream queries handled, by final status",
            ["method", "code"],
            registry=r,
        )
        self.request_seconds = Histogram(
            "rndf_request_seconds",
            "Time to handle one RPC or stream query",
            ["method"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.queue_seconds = Histogram(
            "rndf_queue_seconds",
            "Time a request waits for its batch to start",
            ["model"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "rndf_batch_size", "Samples per forward pass", ["model"], buckets=_BATCH_BUCKETS, registry=r
        )
        self.samples = Counter("rndf_samples_total", "(q, point) samples computed", ["model"], registry=r)
        self.beyond_box_samples = Counter(
            "rndf_beyond_box_samples_total",
            "Samples whose point lay beyond the model's trained box (answered by its bound, rndf.domain)",
            ["model"],
            registry=r,
        )
        self.nonfinite_samples = Counter(
            "rndf_nonfinite_samples_total",
            "Samples whose outputs were NaN or infinite; their pass was refused with INTERNAL",
            ["model"],
            registry=r,
        )
        # how the workers' values of a gauge combine under --processes (multiprocess mode)
        self.queue_samples = Gauge(
            "rndf_queue_samples", "Samples waiting in the batch queue", ["model"], registry=r,
            multiprocess_mode="livesum",
        )
        self.model_info = Gauge(
            "rndf_model_info", "Loaded models (value 1)", ["model", "version"], registry=r,
            multiprocess_mode="livemax",
        )
        self._http = None
        self._lock = threading.Lock()
        self._request_children: dict[tuple[str, str], tuple[Any, Any]] = {}

    def observe_request(self, method: str, code: str, seconds: float) -> None:
        """One finished RPC or stream query; ``code`` is a grpc.StatusCode name, e.g. "OK"."""
        children = self._request_children.get((method, code))
        if children is None:  # labels() looks the series up under a lock: once per pair
            children = self._request_children.setdefault(
                (method, code), (self.requests.labels(method, code), self.request_seconds.labels(method))
            )
        count, seconds_histogram = children
        count.inc()
        seconds_histogram.observe(seconds)

    def rejected(self, method: str, code: str) -> None:
        """A call turned away before its handler ran (e.g. UNAUTHENTICATED): counted, not timed."""
        self.requests.labels(method, code).inc()

    def model_loaded(self, model: str, version: str) -> None:
        self.model_info.labels(model, version).set(1)

    def model_unloaded(self, model: str, version: str) -> None:
        # a worker's value file keeps a removed series: 0 there says "unloaded" (--processes)
        self.model_info.labels(model, version).set(0)
        try:
            self.model_info.remove(model, version)
        except KeyError:  # never set
            pass

    def observer(self, model: str) -> _ModelObserver:
        """Batcher hooks (batcher.BatchObserver) for ``model``."""
        return _ModelObserver(self, model)

    def serve(self, host: str, port: int) -> int:
        """Start the HTTP endpoint; returns the bound port (``port`` 0 picks one)."""
        with self._lock:
            httpd, _ = start_http_server(port, addr=host or "0.0.0.0", registry=self.registry)
            self._http = httpd
            return int(httpd.server_port)

    def close(self) -> None:
        with self._lock:
            if self._http is not None:
                self._http.shutdown()
                self._http.server_close()
                self._http = None


class _ModelObserver:
    def __init__(self, metrics: Metrics, model: str) -> None:
        self._queue_seconds = metrics.queue_seconds.labels(model)
        self._batch_size = metrics.batch_size.labels(model)
        self._samples = metrics.samples.labels(model)
        self._beyond_box = metrics.beyond_box_samples.labels(model)
        self._depth = metrics.queue_samples.labels(model)
        self._nonfinite = metrics.nonfinite_samples.labels(model)
        self._model = model

    def queued(self, seconds: float) -> None:
        self._queue_seconds.observe(seconds)

    def batch(self, samples: int) -> None:
        self._batch_size.observe(samples)
        self._samples.inc(samples)

    def depth(self, samples: int) -> None:
        self._depth.set(samples)

    def nonfinite(self, samples: int) -> None:
        """``samples`` of a pass had a NaN or infinite output: the pass was refused."""
        self._nonfinite.inc(samples)
        log_every(
            logger, ("nonfinite", self._model), logging.ERROR,
            "model %s computed non-finite values for %d samples: the pass was refused (INTERNAL); "
            "the checkpoint may be corrupt", self._model, samples,
        )

    def beyond_box(self, samples: int) -> None:
        """``samples`` of a pass had their point beyond the model's trained box."""
        self._beyond_box.inc(samples)
