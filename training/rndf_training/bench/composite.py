"""The arm-hand composite, timed against its arm: values alone and values + dd/dq, in process
(side by side in one process) and through gRPC (one ``rndf-server`` subprocess serving both).

    python -m rndf_training.bench.composite [--model-dir rndf/models] [--composite iiwa-allegro]
        [--arm iiwa-rndf-k64] [--batches 4096 16384] [--cloud-points 1000] [--repeats 3]
        [--no-grpc] [--out docs/bench/composite]

In process, per batch size B (paired samples: a configuration and a point each, points uniform
in the composite's box, then uniform within 0.15 m of the palm): the arm model's values (what
the ratios divide by), its values + dd/dq, the composite's values, its values + dd/dq over all
23 joints and 29 links, and its min-over-links with the closest link's dd/dq. Each repeat times
them side by side (``timing.measure_side_by_side``); figures are medians over repeats,
microseconds per sample.

Through gRPC, one configuration against ``--cloud-points`` points (cloud mode, what a planner
sends), p50 of the call's latency for the same five, and paired B = 64.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rndf.bundled import bundled_model_dir
from rndf.composite import COMPOSITE_SUFFIX, CompositeModel, load_composite
from rndf.ports import free_port
from rndf_training.bench.server_run import _server_command
from rndf_training.bench.timing import load_average, measure_side_by_side

__all__ = ["MODES", "main", "measure_in_process"]

logger = logging.getLogger(__name__)

MODES = ("arm values", "arm values + dd/dq", "composite values", "composite values + dd/dq",
         "composite closest link + dd/dq")


POINTS = ("workspace", "hand")
HAND_REACH_M = 0.15  # "hand" points: uniform in the cube of this half-width about the palm's origin


def _inputs(composite: CompositeModel, n: int, seed: int,
            points: str = "workspace") -> tuple[torch.Tensor, torch.Tensor]:
    """q (n, 23) within the limits, p (n, 3): "workspace" uniform in the composite's box (an
    obstacle cloud: most points far from the hand, where the chains answer from their links'
    spheres), "hand" uniform within HAND_REACH_M of the palm (a grasp: every chain's network
    runs on every point, the worst case)."""
    g = torch.Generator().manual_seed(seed)
    lower, upper = torch.tensor(composite.robot.joint_limits, dtype=torch.float32).T
    q = lower + torch.rand(n, lower.shape[0], generator=g) * (upper - lower)
    if points == "hand":
        palm = composite.link_poses(q)[:, composite.arm.n_links, :3, 3]  # (n, 3): the first hand link
        return q, palm + (torch.rand(n, 3, generator=g) * 2 - 1) * HAND_REACH_M
    assert composite.domain is not None
    box_lower, box_upper = torch.tensor(composite.domain.lower), torch.tensor(composite.domain.upper)
    p = (box_lower + torch.rand(n, 3, generator=g) * (box_upper - box_lower)).float()
    return q, p


def _calls(composite: CompositeModel, q: torch.Tensor, p: torch.Tensor) -> dict[str, Callable[[], Any]]:
    arm = composite.arm.impl
    q_arm = q[:, : composite.n_arm_joints].contiguous()
    return {
        "arm values": lambda: arm.distance(q_arm, p),
        "arm values + dd/dq": lambda: arm.distance_and_jacobian(q_arm, p, wrt_q=True),
        "composite values": lambda: composite.distance(q, p),
        "composite values + dd/dq": lambda: composite.distance_and_jacobian(q, p, wrt_q=True),
        "composite closest link + dd/dq": lambda: composite.min_distance_and_gradient(q, p, wrt_q=True),
    }


def measure_in_process(composite: CompositeModel, batches: list[int], repeats: int,
                       seed: int = 0, points: tuple[str, ...] = POINTS) -> list[dict]:
    rows = []
    for where, batch in ((where, batch) for where in points for batch in batches):
        q, p = _inputs(composite, batch, seed, where)
        calls = _calls(composite, q, p)
        per_repeat: dict[str, list[float]] = {mode: [] for mode in MODES}
        for _ in range(repeats):
            timed = measure_side_by_side({mode: (fn, 0.3, 3) for mode, fn in calls.items()})
            for mode in MODES:
                per_repeat[mode].append(timed[mode]["median_s"] / batch * 1e6)
        us = {mode: statistics.median(values) for mode, values in per_repeat.items()}
        rows.append({"points": where, "batch": batch, "us_per_sample": us,
                     "ratio_to_arm_values": {mode: us[mode] / us["arm values"] for mode in MODES}})
        logger.info("%s B=%d: %s", where, batch, ", ".join(f"{m} {us[m]:.2f} us" for m in MODES))
    return rows


def _grpc_calls(client: Any, composite_id: str, arm_id: str, q23: np.ndarray, cloud: np.ndarray,
                paired_q: np.ndarray, paired_p: np.ndarray) -> dict[str, Callable[[], Any]]:
    q7 = q23[:, :7]
    return {
        "arm values": lambda: client.distance(q7, cloud, mode="cloud", model_id=arm_id),
        "arm values + dd/dq": lambda: client.distance(q7, cloud, mode="cloud", model_id=arm_id,
                                                      jacobian=True),
        "composite values": lambda: client.distance(q23, cloud, mode="cloud", model_id=composite_id),
        "composite values + dd/dq": lambda: client.distance(q23, cloud, mode="cloud", model_id=composite_id,
                                                            jacobian=True),
        "composite closest link + dd/dq": lambda: client.distance(
            q23, cloud, mode="cloud", model_id=composite_id, jacobian=True, min_over_links=True),
        "arm paired B=64 values": lambda: client.distance(paired_q[:, :7], paired_p, mode="paired",
                                                          model_id=arm_id),
        "composite paired B=64 values + dd/dq": lambda: client.distance(
            paired_q, paired_p, mode="paired", model_id=composite_id, jacobian=True),
    }


def measure_grpc(model_dir: Path, composite: CompositeModel, arm_id: str, cloud_points: int,
                 repeats: int, threads: int, seed: int = 0) -> dict:
    from rndf_client import DistanceClient

    q, p = _inputs(composite, cloud_points, seed)
    q23, cloud = q[:1].numpy(), p.numpy()
    paired_q, paired_p = q[:64].numpy(), p[:64].numpy()
    address = f"127.0.0.1:{free_port()}"
    command = [*_server_command(), "--address", address, "--model-dir", str(model_dir), "--device", "cpu",
               "--require-models", "--torch-threads", str(threads)]
    with tempfile.TemporaryFile("w+") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
        try:
            with DistanceClient(address, timeout=120.0) as client:
                deadline = time.monotonic() + 120
                while True:
                    if process.poll() is not None:
                        log.seek(0)
                        tail = log.read()[-2000:]
                        raise RuntimeError(f"rndf-server exited with {process.returncode}: {tail}")
                    try:
                        ids = {m.id for m in client.list_models(timeout=2.0).models}
                        if composite.model_id in ids:
                            break
                    except Exception:  # not up yet
                        pass
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"{composite.model_id} was not served within 120 s")
                    time.sleep(0.3)
                calls = _grpc_calls(client, composite.model_id, arm_id, q23, cloud, paired_q, paired_p)
                per_repeat: dict[str, list[float]] = {mode: [] for mode in calls}
                for _ in range(repeats):
                    timed = measure_side_by_side({mode: (fn, 0.5, 5) for mode, fn in calls.items()})
                    for mode in calls:
                        per_repeat[mode].append(timed[mode]["median_s"] * 1e3)
        finally:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
    p50 = {mode: statistics.median(values) for mode, values in per_repeat.items()}
    return {"cloud_points": cloud_points, "p50_ms": p50,
            "ratio_to_arm_values": {m: p50[m] / p50["arm values"] for m in MODES}}


def markdown(results: dict) -> str:
    lines = [
        "# The arm-hand composite against its arm",
        "",
        f"`python -m rndf_training.bench.composite` on {results['cpu']} ({results['threads']} torch "
        f"threads), load average (1, 5, 15 min) {results['load_average_start']} at the start and "
        f"{results['load_average_end']} at the end; composite `{results['composite']}` "
        f"({results['composite_architecture']}), arm `{results['arm']}`.",
        "",
        "## In process (paired samples, microseconds per sample; ratio to the arm's values)",
        "",
        "Points: *workspace*, uniform in the composite's box (an obstacle cloud; most points are",
        "beyond the hand chains' boxes, where the chains answer from their links' bounding spheres);",
        f"*hand*, uniform within {HAND_REACH_M} m of the palm (a grasp; every chain's network runs on",
        "every point: the worst case).",
        "",
        "| points | B | " + " | ".join(MODES) + " |",
        "|---" * (len(MODES) + 2) + "|",
    ]
    for row in results["in_process"]:
        cells = [f"{row['us_per_sample'][m]:.2f} ({row['ratio_to_arm_values'][m]:.1f}x)" for m in MODES]
        lines.append(f"| {row.get('points', 'workspace')} | {row['batch']:,} | " + " | ".join(cells) + " |")
    grpc = results.get("grpc")
    if grpc:
        lines += ["", f"## Through gRPC (one configuration against {grpc['cloud_points']:,} points, cloud "
                      "mode; p50 of a call in ms; ratio to the arm's values)", "",
                  "| call | p50 (ms) | ratio |", "|---|---|---|"]
        for mode, value in grpc["p50_ms"].items():
            ratio = grpc["ratio_to_arm_values"].get(mode)
            lines.append(f"| {mode} | {value:.2f} | {'' if ratio is None else f'{ratio:.1f}x'} |")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model-dir", type=Path, default=bundled_model_dir(),
                        help="the folder holding the composite and its arm (default: the bundled models)")
    parser.add_argument("--composite", default="iiwa-allegro", help="composite model id")
    parser.add_argument("--batches", type=int, nargs="+", default=[4096, 16384])
    parser.add_argument("--cloud-points", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads here and in the server")
    parser.add_argument("--no-grpc", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("bench-results/composite"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    path = args.model_dir / f"{args.composite}{COMPOSITE_SUFFIX}"
    composite = load_composite(path, workers=args.threads)
    from rndf_training.bench.runner import _cpu_name

    results: dict[str, Any] = {
        "composite": composite.model_id, "composite_architecture": composite.architecture,
        "arm": composite.arm.checkpoint.model_id, "cpu": _cpu_name(), "threads": torch.get_num_threads(),
        "load_average_start": load_average(),
        "command": "python -m rndf_training.bench.composite " + " ".join(argv or []),
    }
    results["in_process"] = measure_in_process(composite, args.batches, args.repeats)
    if not args.no_grpc:
        results["grpc"] = measure_grpc(args.model_dir, composite, composite.arm.checkpoint.model_id,
                                       args.cloud_points, args.repeats, args.threads)
    results["load_average_end"] = load_average()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.out / "results.md").write_text(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
