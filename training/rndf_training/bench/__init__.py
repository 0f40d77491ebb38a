"""``rndf-bench``: RNDF against the exact reference, side by side, on one shared sample set.

    rndf-bench --data data/iiwa-test                      # bundled models, full run (minutes)
    rndf-bench --data data/iiwa-test --quick              # under a minute
    rndf-bench --data data/iiwa-test --models a.safetensors b.safetensors --out bench-results

One set of (q, p) samples is drawn from a held-out dataset (exact labels) and every method
is measured on it, in microseconds per (q, p) sample with all L links:

- RNDF in process, ``eager`` (the plain PyTorch network: values called on the whole batch,
  derivatives through ``distance_and_jacobian`` in the server's eager chunks) and ``fast``
  (``rndf.fast``), values and values + dd/dq, over batch sizes 1 .. 100,000, on CPU and on
  CUDA when present;
- RNDF through the gRPC server on loopback (a subprocess ``rndf-server``): paired and cloud
  requests, latency percentiles, the server's RSS;
- exact distance per sample over all links in a Python loop: python-fcl against each link's
  convex hull (GJK, the paper's baseline) and against the link mesh (BVH), and coal likewise
  when it is installed; the batched forward kinematics is included in their time;
- the accuracy of each against the dataset's exact labels (RMSE overall, close |d| <= 100 mm
  and far, max error, sign errors), so that the convex-hull shortcut's own error shows.

Writes ``results.json``, ``results.md`` and ``time_per_sample.png`` to ``--out``.

Modules, one job each: :mod:`~rndf_training.bench.settings` (what a run measures),
:mod:`~rndf_training.bench.timing`, :mod:`~rndf_training.bench.samples` (the shared samples and
their accuracy), :mod:`~rndf_training.bench.in_process`, :mod:`~rndf_training.bench.exact`
(python-fcl, coal), :mod:`~rndf_training.bench.server_run` (gRPC), :mod:`~rndf_training.bench.targets`,
:mod:`~rndf_training.bench.report` (JSON, markdown), :mod:`~rndf_training.bench.plot`,
:mod:`~rndf_training.bench.runner` (one run) and :mod:`~rndf_training.bench.cli`.
"""

from __future__ import annotations

from rndf_training.bench.cli import build_parser, main
from rndf_training.bench.exact import bench_exact
from rndf_training.bench.in_process import bench_models
from rndf_training.bench.plot import PAPER, write_plot
from rndf_training.bench.report import write_json, write_markdown
from rndf_training.bench.runner import run_benchmark
from rndf_training.bench.samples import CLOSE_M, accuracy, load_samples
from rndf_training.bench.server_run import bench_grpc
from rndf_training.bench.settings import FULL_BATCHES, QUICK_BATCHES, Settings
from rndf_training.bench.targets import evaluate_targets

__all__ = [
    "CLOSE_M",
    "FULL_BATCHES",
    "PAPER",
    "QUICK_BATCHES",
    "Settings",
    "accuracy",
    "bench_exact",
    "bench_grpc",
    "bench_models",
    "build_parser",
    "evaluate_targets",
    "load_samples",
    "main",
    "run_benchmark",
    "write_json",
    "write_markdown",
    "write_plot",
]
