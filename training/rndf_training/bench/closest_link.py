"""The planner's gradient, timed: values alone, values with every link's dd/dq (the full
Jacobian, then the closest link's row, as min_over_links took it before), and values with
the closest link's dd/dq alone (``min_distance_and_gradient``: one reverse pass seeded at
that link), side by side in one process, per evaluator and batch size.

    python -m rndf_training.bench.closest_link [--model PATH] [--batches 4096 65536]
                                               [--repeats 5] [--paths fast eager] [--json OUT]

Each repeat times the three side by side (``timing.measure_side_by_side``: interleaved
runs, so a slow spell of a shared machine hits them alike); the figures are the medians
over the repeats of each repeat's median, in microseconds per sample, and the ratios to
the values alone.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from rndf.bundled import bundled_model_dir
from rndf.checkpoint import load_checkpoint
from rndf.fast import EagerEvaluator, FastRNDF, fast_evaluator
from rndf_training.bench.timing import load_average, measure_side_by_side

__all__ = ["MODES", "main", "measure_closest_link"]

logger = logging.getLogger(__name__)

MODES = ("values", "full_jacobian_then_min", "closest_link", "smooth_min")
SMOOTH_MIN_TEMPERATURE_M = 0.01  # the smooth minimum's temperature (rndf.smooth_min)
DEFAULT_MODEL = "iiwa-rndf-k64.safetensors"


def _inputs(checkpoint: Any, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """q (n, m) within the joint limits, p (n, 3) within the trained box (what is served)."""
    g = torch.Generator().manual_seed(seed)
    lower, upper = torch.tensor(checkpoint.robot.joint_limits, dtype=torch.float32).T  # (m,), (m,)
    q = lower + torch.rand(n, lower.shape[0], generator=g) * (upper - lower)
    box = checkpoint.domain
    box_lower = torch.tensor(box.lower if box else (-1.0, -1.0, -1.0))
    box_upper = torch.tensor(box.upper if box else (1.0, 1.0, 1.0))
    p = box_lower + torch.rand(n, 3, generator=g) * (box_upper - box_lower)
    return q, p


def _calls(
    evaluator: FastRNDF | EagerEvaluator, q: torch.Tensor, p: torch.Tensor
) -> dict[str, Callable[[], Any]]:
    rows = torch.arange(q.shape[0])

    def full_then_min() -> Any:
        d, dd_dq, _ = evaluator.distance_and_jacobian(q, p, wrt_q=True, wrt_p=False)
        assert dd_dq is not None
        link = d.min(dim=1).indices  # (B,)
        return dd_dq[rows, link]  # (B, m)

    from rndf.smooth_min import smooth_min_distance_and_gradient

    return {
        "values": lambda: evaluator.distance(q, p),
        "full_jacobian_then_min": full_then_min,
        "closest_link": lambda: evaluator.min_distance_and_gradient(q, p, wrt_q=True, wrt_p=False),
        "smooth_min": lambda: smooth_min_distance_and_gradient(
            evaluator, q, p, temperature=SMOOTH_MIN_TEMPERATURE_M, wrt_q=True),
    }


def _compute_calls(
    checkpoint: Any, evaluator: Any, q: torch.Tensor, p: torch.Tensor
) -> dict[str, Callable[[], Any]]:
    """The server's compute layer (an rndf_server.compute.Evaluator): a paired Distance query
    with min_over_links, values only, then with dd/dq by the full per-link Jacobian (the kind
    it had before closest_only), then by the closest link alone."""
    from rndf_server import compute

    n_links = checkpoint.network.n_links

    def query(jacobian: bool, closest_only: bool, temperature: float = 0.0) -> Callable[[], Any]:
        def run() -> Any:
            work = compute.DistanceWork(q, p, n_links=n_links, cloud=False, jacobian=jacobian,
                                        min_over_links=True, smooth_min_temperature=temperature)
            if jacobian and not closest_only:
                work.kind = compute.Kind(True, False)  # every link's dd/dq, then the closest's row
            return compute.run(work, evaluator, max_samples=q.shape[0])

        return run

    return {"values": query(False, False), "full_jacobian_then_min": query(True, False),
            "closest_link": query(True, True), "smooth_min": query(True, True, SMOOTH_MIN_TEMPERATURE_M)}


def measure_closest_link(
    model: Path,
    batches: list[int],
    *,
    repeats: int = 5,
    paths: tuple[str, ...] = ("fast", "eager", "compute"),
    min_time_s: float = 0.3,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """One row per (path, batch): us/sample of each mode (median over ``repeats``), every
    repeat's figures, and each mode's ratio to the values alone. Paths: "fast" (FastRNDF:
    the C kernel where it builds), "torch" (FastRNDF's torch path, as on CUDA), "eager" (the
    eager network), "compute" (the server's compute layer on the fast path: a Distance
    query's work, the trained box's bound)."""
    checkpoint = load_checkpoint(model)
    network = checkpoint.network
    rows = []
    for path in paths:
        evaluator = (EagerEvaluator(network) if path == "eager"
                     else fast_evaluator(network, native=False if path == "torch" else None))
        kernel = getattr(evaluator, "values_kernel", "torch")
        threads = torch.get_num_threads()
        if path == "compute":
            from rndf_server import compute

            served = compute.Evaluator(network, domain=checkpoint.domain)
            threads = served.caller_intra_op_threads  # as the server's batcher thread runs it
        for batch in batches:
            q, p = _inputs(checkpoint, batch, seed)
            calls = _compute_calls(checkpoint, served, q, p) if path == "compute" else _calls(evaluator, q, p)
            per_repeat: dict[str, list[float]] = {mode: [] for mode in MODES}
            previous = torch.get_num_threads()
            torch.set_num_threads(threads)
            try:
                with torch.inference_mode():
                    for _ in range(repeats):
                        plans = {mode: (fn, min_time_s, 2) for mode, fn in calls.items()}
                        timed = measure_side_by_side(plans)
                        for mode in MODES:
                            per_repeat[mode].append(timed[mode]["median_s"] / batch * 1e6)
            finally:
                torch.set_num_threads(previous)
            us = {mode: statistics.median(values) for mode, values in per_repeat.items()}
            ratios = [c / v for c, v in zip(per_repeat["closest_link"], per_repeat["values"], strict=True)]
            rows.append({
                "path": path, "kernel": kernel, "batch": batch, "repeats": repeats, "us_per_sample": us,
                "per_repeat_us": per_repeat,
                "ratio_to_values": {mode: us[mode] / us["values"] for mode in MODES},
                "closest_over_values_per_repeat": ratios,
                "intra_op_threads": threads, "load_average": load_average(),
            })
            logger.info("%s batch %d: %s", path, batch, us)
    return rows


def _table(rows: list[dict[str, Any]]) -> str:
    lines = ["| path (kernel) | batch | values us/sample | + full dd/dq, then min "
             f"| min + dd/dq (closest link) | smooth min (T = {SMOOTH_MIN_TEMPERATURE_M} m) + dd/dq "
             "| full / values | closest / values | smooth / values |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        us, ratio = row["us_per_sample"], row["ratio_to_values"]
        lines.append(f"| {row['path']} ({row['kernel']}) | {row['batch']:,} | {us['values']:.2f} | "
                     f"{us['full_jacobian_then_min']:.2f} | {us['closest_link']:.2f} | "
                     f"{us['smooth_min']:.2f} | "
                     f"{ratio['full_jacobian_then_min']:.2f}x | {ratio['closest_link']:.2f}x | "
                     f"{ratio['smooth_min']:.2f}x |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=bundled_model_dir() / DEFAULT_MODEL)
    parser.add_argument("--batches", type=int, nargs="+", default=[4096, 65536])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--paths", nargs="+", choices=("fast", "torch", "eager", "compute"),
                        default=["fast", "eager", "compute"])
    parser.add_argument("--min-time", type=float, default=0.3, help="seconds per mode and repeat, at least")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rows = measure_closest_link(args.model, args.batches, repeats=args.repeats, paths=tuple(args.paths),
                                min_time_s=args.min_time)
    print(_table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
