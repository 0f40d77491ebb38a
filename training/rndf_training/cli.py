"""``rndf-train``: datasets, training and evaluation from the command line.

    rndf-train data  --robot iiwa --configs 50000 --seed 0 --out data/iiwa-train
    rndf-train data  --robot iiwa --configs 50000 --seed 0 --shards 0:50 --out part-a
    rndf-train merge-data data/iiwa-train part-a part-b
    rndf-train stats data/iiwa-train
    rndf-train check-gt --robot iiwa
    rndf-train eval --model runs/iiwa-rndf-k64/best.safetensors --data data/iiwa-test
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = ["main"]

logger = logging.getLogger("rndf_training")
_STARTED = time.perf_counter()  # this module loads as rndf-train starts: the wall time's origin


def _package_map(items: Sequence[str]) -> tuple[tuple[str, str], ...]:
    pairs = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise argparse.ArgumentTypeError(f"--package-map takes NAME=DIR, got {item!r}")
        pairs.append((name, path))
    return tuple(pairs)


def _number_list(kind: type, what: str) -> Callable[[str], tuple]:
    """An argparse type for comma-separated numbers: "1,1,2.5" -> (1.0, 1.0, 2.5) with float."""
    def parse(text: str) -> tuple:
        try:
            return tuple(kind(item) for item in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"takes comma-separated {what}, got {text!r}") from None
    return parse


class _DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that ends each option's line with its default, unless the help names it already or
    there is none to name (a flag, a required option, an empty list)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if ("default" in text or not action.option_strings or isinstance(default, bool)
                or default in (None, argparse.SUPPRESS, (), [])):
            return text
        return f"{text} (default: {default})"


def _add_robot_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="iiwa",
                        help="preset name (iiwa, allegro) or path to a URDF file (default: iiwa)")
    parser.add_argument("--package-map", action="append", default=[], metavar="NAME=DIR",
                        help="directory for package://NAME/ mesh URIs (repeatable)")
    parser.add_argument("--geometry", choices=["collision", "visual"], default=None,
                        help="URDF geometry to use (default: the preset's, else collision)")


def _shard_range(text: str) -> tuple[int, int]:
    """An argparse type for --shards: "START:STOP" -> (START, STOP)."""
    start, sep, stop = text.partition(":")
    try:
        if sep:
            return int(start), int(stop)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"takes START:STOP (shard indices, STOP excluded), got {text!r}")


def _cmd_data(args: argparse.Namespace) -> int:
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    from rndf_training.dataset import RobotSpec, generate_dataset
    from rndf_training.sampler import SamplerConfig

    workspace = tuple(args.workspace) if args.workspace else ()
    if args.workspace_of:
        if workspace:
            raise SystemExit("rndf-train data: give --workspace or --workspace-of, not both")
        from rndf_training.sampler import default_workspace

        other = RobotSpec(args.workspace_of, _package_map(args.package_map)).load()
        workspace = tuple(float(x) for x in default_workspace(other, args.near_margin).reshape(-1))
    config = SamplerConfig(
        points_per_link=args.points_per_link,
        limit_expansion=args.limit_expansion,
        surface_band=args.surface_band,
        near_margin=args.near_margin,
        fraction_surface=args.mix[0],
        fraction_inside=args.mix[1],
        fraction_near=args.mix[2],
        fraction_far=args.mix[3],
        workspace=workspace,
    )
    spec = RobotSpec(args.robot, _package_map(args.package_map), args.geometry)
    # log records (the robot's mesh warning, say) print above the bar, not through it
    with logging_redirect_tqdm(), tqdm(total=args.configs, unit="config", desc="ground truth",
                                       disable=args.quiet) as bar:
        result = generate_dataset(
            spec,
            args.out,
            n_configs=args.configs,
            seed=args.seed,
            sampler_config=config,
            shard_size=args.shard_size,
            workers=args.workers,
            progress=bar.update,
            shards=args.shards,
        )
    m = result.manifest
    if "shard_range" in m:
        start, stop = m["shard_range"]
        print(f"shards {start}:{stop} of dataset {args.out}: {m['n_samples']} samples; "
              f"{result.generated_shards} generated, {result.reused_shards} reused; {result.seconds:.1f} s")
        print("join every range with: rndf-train merge-data OUT PART...")
        return 0
    stats = m["statistics"]
    print(f"dataset {args.out}: {m['n_configs']} configurations x {m['points_per_config']} points "
          f"= {m['n_samples']} samples, {len(m['robot']['link_names'])} links each")
    print(f"shards: {result.generated_shards} generated, {result.reused_shards} reused; generating them "
          f"{result.seconds:.1f} s ({result.samples_per_second:,.0f} labelled samples/s), "
          f"{time.perf_counter() - _STARTED:.1f} s in all (with start-up, meshes and statistics)")
    print(f"inside {stats['inside_fraction']:.3f}, within 30 mm {stats['within_30mm_fraction']:.3f}, "
          f"within 100 mm {stats['within_100mm_fraction']:.3f}")
    return 0


def _cmd_merge_data(args: argparse.Namespace) -> int:
    from rndf_training.dataset_merge import merge_datasets

    m = merge_datasets(args.out, args.parts)
    print(f"dataset {args.out}: {len(m['shards'])} shards of {len(args.parts)} parts, "
          f"{m['n_configs']} configurations, {m['n_samples']} samples")
    return 0


def _cmd_stats(args: argparse.Namespace) -> int:
    from rndf_training.dataset import Dataset, dataset_statistics
    from rndf_training.reports import statistics_markdown

    dataset = Dataset(args.data)
    stats = dataset_statistics(dataset)
    print(json.dumps(stats, indent=2) if args.json else statistics_markdown(dataset, stats))
    return 0


def _cmd_check_gt(args: argparse.Namespace) -> int:
    from rndf_training.reference_checks import run_checks

    spec_robot = args.robot
    report = run_checks(spec_robot, dict(_package_map(args.package_map)), args.geometry,
                        n_configs=args.configs, n_points=args.points, seed=args.seed,
                        fk_configs=args.fk_configs)
    print(json.dumps(report, indent=2) if args.json else report["markdown"])
    return 0 if report["passed"] else 1


def _cmd_fit(args: argparse.Namespace) -> int:
    from rndf_training.train import TrainConfig, fit
    from rndf_training.train.distributed import is_main_process

    config = TrainConfig(
        arch=args.arch, k=args.k, head_widths=args.head_widths, epochs=args.epochs,
        batch_size=args.batch_size, lr=args.lr, final_lr_ratio=args.final_lr_ratio,
        warmup_steps=args.warmup_steps,
        weight_decay=args.weight_decay, clip_grad_norm=args.clip_grad_norm, close_weight=args.close_weight,
        link_weights=args.link_weights, oversample_links=args.oversample_links,
        oversample_factor=args.oversample_factor, epoch_samples=args.epoch_samples,
        val_fraction=args.val_fraction, patience=args.patience, seed=args.seed,
        device=args.device, threads=args.threads, max_minutes=args.max_minutes,
        run_minutes=args.run_minutes,
        model_id=args.model_id or "", model_version=args.model_version, compile=args.compile,
        native=args.native,
    )
    summary = fit(args.data, args.out, config, resume=args.resume, progress=not args.quiet)
    if not is_main_process():  # under torchrun, rank 0 reports the run
        return 0
    objective = "RMSE"
    if config.close_weight != 1.0:
        objective += f" (close outputs weighted {config.close_weight:g})"
    if config.link_weights:
        objective += " (links weighted " + ", ".join(f"{w:g}" for w in config.link_weights) + ")"
    if config.oversample_links:
        objective += (f" (samples near links {', '.join(map(str, config.oversample_links))} drawn "
                      f"{config.oversample_factor}x)")
    print(f"{summary['model_id']}: best validation {objective} {summary['best_val_rmse_mm']:.3f} mm at epoch "
          f"{summary['best_epoch']} of {summary['epochs_done']} ({summary['stop_reason']}); "
          f"{summary['train_seconds'] / 60:.1f} min on {summary['hardware']}")
    print(f"checkpoint: {args.out}/best.safetensors")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from rndf.checkpoint import record_evaluation
    from rndf_training.evaluate import (
        EvalConfig,
        checkpoint_record,
        default_out_dir,
        evaluate_checkpoint,
        report_markdown,
        write_outputs,
    )

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    config = EvalConfig(chunk_size=args.chunk_size, jacobian_samples=args.jacobian_samples,
                        iso_configs=args.iso_configs, iso_resolution=args.iso_resolution,
                        seed=args.seed)
    evaluation = evaluate_checkpoint(args.model, args.data, device=args.device, config=config,
                                     robot=args.robot)
    out = args.out if args.out else default_out_dir(args.model)
    paths = write_outputs(evaluation, out, targets=args.targets)
    if args.json:
        with open(paths["report_json"]) as f:
            print(f.read(), end="")
    else:
        print(report_markdown(evaluation.results, targets=args.targets))
    for path in paths.values():
        print(f"wrote {path}")
    if args.record:
        from rndf_training.evaluate.composite import is_composite, record_composite_evaluation

        record = record_composite_evaluation if is_composite(args.model) else record_evaluation
        record(args.model, checkpoint_record(evaluation.results))
        print(f"recorded the figures in {args.model}")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from rndf_training.compare import comparison_markdown, load_rows

    rows = load_rows(args.reports)
    text = comparison_markdown(rows, title=args.title)
    print(text, end="")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        Path(args.out).with_suffix(".json").write_text(json.dumps(rows, indent=2) + "\n")
        print(f"wrote {args.out} and {Path(args.out).with_suffix('.json')}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rndf-train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="generate an exact ground-truth dataset (resumable)")
    _add_robot_arguments(data)
    data.add_argument("--configs", type=int, required=True, help="number of configurations")
    data.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    data.add_argument("--out", required=True, help="output directory")
    data.add_argument("--points-per-link", type=int, default=25,
                      help="points per configuration and link (default 25)")
    data.add_argument("--limit-expansion", type=float, default=0.05,
                      help="widen joint limits by this fraction of their range (default 0.05)")
    data.add_argument("--surface-band", type=float, default=0.03,
                      help="d_s in metres: surface points within this of the surface (0.03)")
    data.add_argument("--near-margin", type=float, default=0.1,
                      help="near points: link bounding box grown by this (m, default 0.1)")
    data.add_argument("--mix", type=float, nargs=4, default=[0.44, 0.20, 0.20, 0.16],
                      metavar=("SURFACE", "INSIDE", "NEAR", "FAR"),
                      help="fractions of point kinds (default 0.44 0.20 0.20 0.16)")
    data.add_argument("--workspace", type=float, nargs=6, default=None,
                      metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                      help="box for far points (m; default: the robot's reach + near margin)")
    data.add_argument("--workspace-of", default=None, metavar="ROBOT",
                      help="box for far points: another robot's reach + near margin, in its base frame "
                           "(a preset or URDF sharing this robot's base frame: the Allegro palm over the "
                           "whole hand's reach, so that its model answers wherever a finger's does)")
    data.add_argument("--shard-size", type=int, default=500, help="configurations per shard")
    data.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    data.add_argument("--shards", type=_shard_range, default=None, metavar="START:STOP",
                      help="generate only shards START..STOP-1 of this dataset (one machine's part; "
                           "join the parts with merge-data)")
    data.add_argument("--quiet", action="store_true", help="no progress bar")
    data.set_defaults(run=_cmd_data)

    merge = sub.add_parser("merge-data", help="join dataset parts made with --shards into one dataset")
    merge.add_argument("out", help="the merged dataset's directory (new or empty)")
    merge.add_argument("parts", nargs="+", help="the parts' directories")
    merge.set_defaults(run=_cmd_merge_data)

    stats = sub.add_parser("stats", help="print a dataset's sampling statistics")
    stats.add_argument("data", help="dataset directory")
    stats.add_argument("--json", action="store_true", help="print JSON instead of markdown")
    stats.set_defaults(run=_cmd_stats)

    fit = sub.add_parser("fit", help="train RNDF or a baseline (resumable)",
                         formatter_class=_DefaultsHelpFormatter)
    fit.add_argument("--data", required=True, help="training dataset directory")
    fit.add_argument("--out", required=True, help="run directory (checkpoints, logs)")
    fit.add_argument("--arch", choices=["rndf", "multihead", "njsdf"], default="rndf",
                     help="RNDF, or one of the paper's baselines")
    fit.add_argument("--k", type=int, default=64, help="RNDF feature size K (64 or 128)")
    fit.add_argument("--head-widths", type=_number_list(int, "whole numbers"), default=(64, 32, 16, 8),
                     metavar="W,W,...", help="RNDF heads: the passed feature's width, then the tail's "
                                             "hidden widths (default: the paper's 64,32,16,8)")
    fit.add_argument("--epochs", type=int, default=100,
                     help="at most this many (early stopping may end sooner)")
    # batch, lr and clipping defaults: TrainConfig's (why these, there; a test holds them equal)
    fit.add_argument("--batch-size", type=int, default=1024, help="(q, p) samples per step")
    fit.add_argument("--lr", type=float, default=5e-3, help="peak learning rate (cosine decay)")
    fit.add_argument("--final-lr-ratio", type=float, default=0.01,
                     help="the learning rate decays to --lr times this")
    fit.add_argument("--warmup-steps", type=int, default=500, help="linear warm-up from 0")
    fit.add_argument("--weight-decay", type=float, default=0.0, help="Adam's weight decay")
    fit.add_argument("--clip-grad-norm", type=float, default=0.5, metavar="N",
                     help="rescale each step's gradient to a global L2 norm of at most N (0: off; "
                          "default 0.5). May change on --resume")
    fit.add_argument("--close-weight", type=float, default=1.0, metavar="W",
                     help="loss weight of the outputs whose true distance is within 100 mm (the others: "
                          "1); 1 is the paper's plain RMSE (default). May change on --resume")
    fit.add_argument("--link-weights", type=_number_list(float, "numbers"), default=(), metavar="W0,W1,...",
                     help="one factor per link on its outputs' loss weights, comma-separated "
                          "(default: all 1). May change on --resume")
    fit.add_argument("--oversample-links", type=_number_list(int, "whole numbers"), default=(),
                     metavar="I,J,...",
                     help="link indices, comma-separated: the samples within 100 mm of any of them are "
                          "drawn --oversample-factor times as often (default: none, uniform)")
    fit.add_argument("--oversample-factor", type=int, default=1, metavar="F",
                     help="how many times as often those samples are drawn (at least 2 with "
                          "--oversample-links)")
    fit.add_argument("--epoch-samples", type=int, default=0,
                     help="samples per epoch (default: the whole training split)")
    fit.add_argument("--val-fraction", type=float, default=0.02,
                     help="fraction of the configurations held out for validation")
    fit.add_argument("--patience", type=int, default=15, help="early-stopping patience (epochs)")
    fit.add_argument("--seed", type=int, default=0, help="initial weights, validation split, sampling")
    fit.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    fit.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    fit.add_argument("--max-minutes", type=float, default=0.0,
                     help="stop once the run's training time, summed over every resumed part, "
                          "reaches this; continue later with --resume (0: no limit)")
    fit.add_argument("--run-minutes", type=float, default=0.0,
                     help="stop after this much training in this invocation (for a session's "
                          "share); continue later with --resume (0: no limit)")
    fit.add_argument("--model-id", default=None,
                     help="the checkpoint's model id (default: ROBOT-ARCH[-kK]-RUN, RUN the --out "
                          "directory's name, never a bundled model's id)")
    fit.add_argument("--model-version", default="1.0.0", help="the checkpoint's model version")
    fit.add_argument("--compile", action="store_true", help="torch.compile the training forward")
    fit.add_argument("--native", choices=("auto", "on", "off"), default="auto",
                     help="RNDF on the CPU: losses and gradients by the C kernel (1.8-2.5x torch's "
                          "speed per step, same gradients to float32 rounding); auto: where it builds")
    fit.add_argument("--resume", action="store_true", help="continue the run in --out")
    fit.add_argument("--quiet", action="store_true")
    fit.set_defaults(run=_cmd_fit)

    ev = sub.add_parser("eval", help="evaluate a checkpoint on a held-out dataset "
                                     "(Table I metrics, Jacobians, figures)")
    ev.add_argument("--model", required=True,
                    help="checkpoint (.safetensors) or composite description (.composite.json)")
    ev.add_argument("--data", required=True, help="test dataset directory")
    ev.add_argument("--out", default=None,
                    help="output directory (default: <model dir>/<model stem>-eval)")
    ev.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    ev.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    ev.add_argument("--chunk-size", type=int, default=16384, help="samples per forward pass")
    ev.add_argument("--jacobian-samples", type=int, default=500,
                    help="samples for the dd/dq check against finite differences (0: skip)")
    ev.add_argument("--iso-configs", type=int, default=3,
                    help="test configurations in isosurface.png (0: no figure)")
    ev.add_argument("--iso-resolution", type=int, default=80, help="marching-cubes grid per axis")
    ev.add_argument("--seed", type=int, default=0, help="draws the Jacobian samples and iso configs")
    ev.add_argument("--robot", default=None,
                    help="robot preset or URDF for meshes and ground truth (default: the model's)")
    ev.add_argument("--json", action="store_true", help="print report.json instead of markdown")
    ev.add_argument("--targets", action="store_true",
                    help="also judge the model against this project's targets (worst / first link "
                         "close RMSE <= 1.5, once the close RMSE is within range)")
    ev.add_argument("--record", action="store_true",
                    help="write the figures (metres) into the checkpoint; the server reports them")
    ev.set_defaults(run=_cmd_eval)

    compare = sub.add_parser("compare", help="the paper's Table I for several evaluated models "
                                             "side by side, with their training budgets")
    compare.add_argument("reports", nargs="+", help="report.json files written by rndf-train eval")
    compare.add_argument("--out", default=None, help="also write this markdown file (and .json)")
    compare.add_argument("--title", default="Architecture comparison")
    compare.set_defaults(run=_cmd_compare)

    check = sub.add_parser("check-gt", help="check FK and ground truth against PyBullet, "
                                            "trimesh and python-fcl")
    _add_robot_arguments(check)
    check.add_argument("--configs", type=int, default=20, help="configurations (default 20)")
    check.add_argument("--points", type=int, default=2000, help="points per configuration")
    check.add_argument("--fk-configs", type=int, default=1000, help="configurations for FK check")
    check.add_argument("--seed", type=int, default=7)
    check.add_argument("--json", action="store_true")
    check.set_defaults(run=_cmd_check_gt)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from rndf.assets import RobotAssetError
    from rndf.checkpoint import CheckpointError
    from rndf_training.dataset import DatasetError

    try:
        return int(args.run(args))
    except (RobotAssetError, DatasetError, CheckpointError, ValueError, argparse.ArgumentTypeError) as exc:
        print(f"rndf-train {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rndf-train {args.command}: interrupted; run it again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
