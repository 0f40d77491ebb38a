"""The ``rndf-bench`` command line: arguments to :class:`Settings`, the run, a summary."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from rndf_training.bench.report import fmt
from rndf_training.bench.runner import run_benchmark
from rndf_training.bench.settings import FULL_BATCHES, QUICK_BATCHES, Settings

__all__ = ["build_parser", "main"]


def _model_paths(models: Sequence[Path]) -> tuple[Path, ...]:
    if models:
        return tuple(models)
    from rndf.bundled import bundled_model_dir

    return tuple(sorted(bundled_model_dir().glob("*.safetensors")))


def build_parser() -> argparse.ArgumentParser:
    import rndf_training.bench  # its docstring's first paragraph is the description

    description = (rndf_training.bench.__doc__ or "").split("\n\n")[0]
    parser = argparse.ArgumentParser(prog="rndf-bench", description=description)
    parser.add_argument(
        "--data",
        type=Path,
        default=Path("data/iiwa-test"),
        help="held-out data set directory with exact labels (default: data/iiwa-test)",
    )
    parser.add_argument(
        "--models",
        type=Path,
        nargs="*",
        default=None,
        help="checkpoints (.safetensors); default: the bundled rndf/models/*.safetensors",
    )
    parser.add_argument("--out", type=Path, default=Path("bench-results"), help="output directory")
    parser.add_argument(
        "--composite",
        metavar="MODEL_DIR",
        type=Path,
        nargs="?",
        const=Path(""),
        default=None,
        help="also time the iiwa-allegro composite against its arm, in process and through gRPC "
        "(python -m rndf_training.bench.composite; MODEL_DIR holds it, default the bundled models; "
        "written to OUT/composite/)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="a run of under a minute (fewer sizes and samples)"
    )
    parser.add_argument(
        "--batches",
        type=str,
        default=None,
        help=f"comma-separated batch sizes (default {','.join(map(str, FULL_BATCHES))}; "
        f"quick {','.join(map(str, QUICK_BATCHES))})",
    )
    parser.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="auto: CPU, and CUDA as well when present",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch threads, in process and in the server (default: torch's default)",
    )
    parser.add_argument(
        "--exact-samples",
        type=int,
        default=None,
        help="samples for the exact methods' Python loops (default 2000; quick 300)",
    )
    parser.add_argument(
        "--min-time", type=float, default=None, help="seconds per timing (default 0.5; quick 0.1)"
    )
    parser.add_argument(
        "--latency-requests",
        type=int,
        default=None,
        help="requests for the gRPC latency percentiles (default 300; quick 50)",
    )
    parser.add_argument("--no-grpc", action="store_true", help="skip the gRPC measurements")
    parser.add_argument(
        "--server-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra rndf-server argument, repeatable (e.g. --server-arg=--max-delay-us=0)",
    )
    parser.add_argument(
        "--fast-workers",
        type=int,
        default=0,
        help="worker threads of the fast path, in process and in the server (0 = torch threads; "
        "1 = one chunk at a time on torch's intra-op threads)",
    )
    parser.add_argument("--no-exact", action="store_true", help="skip python-fcl and coal")
    parser.add_argument("--seed", type=int, default=0, help="seed of the shared sample draw")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    import torch

    from rndf_training.dataset import DatasetError

    models = _model_paths(args.models or ())
    if not models:
        print("rndf-bench: no models: pass --models, or bundle checkpoints in rndf/models/", file=sys.stderr)
        return 2
    missing = [m for m in models if not Path(m).is_file()]
    if missing:
        print(f"rndf-bench: model file(s) not found: {', '.join(map(str, missing))}", file=sys.stderr)
        return 2
    try:
        batches = (
            tuple(int(b) for b in args.batches.split(","))
            if args.batches
            else (QUICK_BATCHES if args.quick else FULL_BATCHES)
        )
    except ValueError:
        print(
            f"rndf-bench: --batches must be comma-separated integers, got {args.batches!r}", file=sys.stderr
        )
        return 2
    if not batches or min(batches) < 1:
        print("rndf-bench: batch sizes must be >= 1", file=sys.stderr)
        return 2
    devices = (
        ("cpu",)
        if args.device == "cpu"
        else ("cuda",)
        if args.device == "cuda"
        else (("cpu", "cuda") if torch.cuda.is_available() else ("cpu",))
    )
    if "cuda" in devices and not torch.cuda.is_available():
        print("rndf-bench: --device cuda, but torch sees no CUDA device", file=sys.stderr)
        return 2
    quick = args.quick
    settings = Settings(
        data=args.data,
        models=tuple(Path(m) for m in models),
        out=args.out,
        quick=quick,
        batches=tuple(sorted(set(batches))),
        devices=devices,
        threads=args.threads,
        exact_samples=args.exact_samples or (300 if quick else 2000),
        min_time_s=args.min_time if args.min_time is not None else (0.1 if quick else 0.5),
        grpc=not args.no_grpc,
        exact=not args.no_exact,
        seed=args.seed,
        latency_requests=args.latency_requests or (50 if quick else 300),
        server_args=tuple(args.server_arg),
        fast_workers=args.fast_workers,
    )

    def record(line: str) -> None:
        print(line, flush=True)

    try:
        results = run_benchmark(settings, record)
    except DatasetError as exc:
        print(f"rndf-bench: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {settings.out / 'results.md'}, results.json, time_per_sample.png "
        f"in {results['meta']['seconds']:.1f} s"
    )
    if args.composite is not None:
        from rndf_training.bench import composite

        composite_args = ["--out", str(settings.out / "composite"), "--threads", str(args.threads or 1)]
        if str(args.composite):
            composite_args += ["--model-dir", str(args.composite)]
        if args.no_grpc:
            composite_args.append("--no-grpc")
        if quick:
            composite_args += ["--batches", "4096", "--repeats", "1"]
        composite.main(composite_args)
    for t in results["targets"]:
        met = "-" if t["passed"] is None else ("met" if t["passed"] else "NOT met")
        print(f"  {t['target']}: {fmt(t['value'])} (goal {t['goal']}): {met}")
    return 0
