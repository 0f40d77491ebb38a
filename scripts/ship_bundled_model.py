"""Ship a finished training stage as a bundled iiwa model: the mechanical steps.

    python scripts/ship_bundled_model.py 128     # runs/iiwa-rndf-k128 -> rndf/models, docs/models

1. copies the run's best checkpoint to rndf/models/iiwa-rndf-k<K>.safetensors, refusing one
   whose model id is not that file's or whose version is already bundled with other weights;
2. evaluates it on the held-out set into docs/models/iiwa-rndf-k<K> and records the figures
   in the checkpoint (``rndf-train eval --record``), which the server reports;
3. copies the run's log.csv and summary.json beside that report, as training-log.csv and
   training-summary.json: the record of how the model was trained, from which the next
   shipment tells the epochs it adds (a run trained from scratch replaces the record; its
   stage is then all its epochs). The resumable state.pt stays in the run's folder, outside
   git (docs/models/README.md, "Reproducing the bundled models");
4. runs scripts/link6_recess.py on every bundled model;
5. prints the figures docs/models/README.md quotes, beside the previous bundled model's.

The prose of docs/models/README.md, the last stage of scripts/train_bundled_models.sh and the
bench rerun (docs/bench) are then updated by hand: they say why, which a script cannot.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import torch

from rndf.checkpoint import CheckpointError, load_checkpoint
from rndf_training.cli import main as rndf_train

ROOT = Path(__file__).resolve().parent.parent
# a run's file -> its name in the model's report folder, committed with the model
TRAINING_RECORDS = {"log.csv": "training-log.csv", "summary.json": "training-summary.json"}


def _from_root(relative: str) -> Path:
    """ROOT / relative, written relative to the working directory when under it, so that the
    reports record the repository's paths (``rndf/models/...``), not this machine's."""
    path = ROOT / relative
    try:
        return path.relative_to(Path.cwd())
    except ValueError:
        return path


class ShipError(Exception):
    """A refusal: the message says what is wrong and nothing has been copied."""


def _log_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[name], sb[name]) for name in sa)


def check_shippable(best: Path, bundled: Path, model_id: str) -> None:
    """Refuses a checkpoint of another model, or a new file under an already bundled version."""
    if not best.exists():
        raise ShipError(f"{best}: no best checkpoint; has the run trained?")
    try:
        new = load_checkpoint(best)
    except CheckpointError as err:
        raise ShipError(f"{best}: {err}") from err
    if new.model_id != model_id:
        raise ShipError(f"{best}: model id {new.model_id!r}, expected {model_id!r}")
    if bundled.exists():
        old = load_checkpoint(bundled)
        if old.model_version == new.model_version and not _same_weights(old.network, new.network):
            raise ShipError(f"{best}: version {new.model_version} is already bundled in {bundled} "
                            "with other weights; train the stage with a new --model-version")


def figures(report: dict) -> dict:
    """The figures the model docs quote, from an evaluation report.json."""
    distance = report["distance"]
    per_link = distance["per_link"]
    ratio = distance["close_rmse_ratio"]
    close_by_link = {link["link"]: link["rmse_close_mm"] for link in per_link}
    jacobian = report.get("jacobian") or {}
    cosine = (jacobian.get("overall") or {}).get("cosine", {}).get("median")
    iou = [iso["voxel_iou"] for iso in report.get("isosurface", [])]
    return {
        "version": report["model"]["model_version"],
        "close_mm": distance["mean_of_links"]["rmse_close_mm"],
        "far_mm": distance["mean_of_links"]["rmse_far_mm"],
        "accuracy": distance["mean_of_links"]["accuracy"],
        "min_link_accuracy": min(link["accuracy"] for link in per_link),
        "pooled_close_mm": distance["pooled"]["rmse_close_mm"],
        "pooled_far_mm": distance["pooled"]["rmse_far_mm"],
        "pooled_mae_mm": distance["pooled"].get("mae_mm"),  # reports before MAE have none
        "max_error_mm": distance["max_abs_error_mm"],
        "ratio": ratio["value"],
        "worst_link": ratio["worst_link"],
        "worst_close_mm": close_by_link[ratio["worst_link"]],
        "first_link": ratio["first_link"],
        "first_close_mm": close_by_link[ratio["first_link"]],
        "close_by_link_mm": close_by_link,
        "jacobian_cosine_median": cosine,
        "iou_range": (min(iou), max(iou)) if iou else None,
    }


def continued_epochs(committed: list[dict[str, str]], run: list[dict[str, str]]) -> int:
    """The epochs of the committed training log that the run continues: all of them where the
    run's log begins with the committed log, 0 where the run is a new one (trained from scratch)."""
    return len(committed) if committed and run[:len(committed)] == committed else 0


def training_figures(summary: dict, log: list[dict[str, str]], previous_epochs: int) -> dict:
    """The stage's figures: epochs, best epoch and its objectives, minutes, seconds an epoch."""
    best = next(row for row in log if int(row["epoch"]) == summary["best_epoch"])
    stage = [float(row["seconds"]) for row in log if int(row["epoch"]) > previous_epochs]
    return {
        "epochs": (previous_epochs, summary["epochs_done"]),
        "stop_reason": summary["stop_reason"],
        "best_epoch": summary["best_epoch"],
        "train_objective_mm": float(best["train_rmse_mm"]),
        "val_objective_mm": summary["best_val_rmse_mm"],
        "total_train_minutes": summary["train_seconds"] / 60,
        "stage_minutes": sum(stage) / 60,
        "stage_wall_minutes": summary["wall_seconds_this_run"] / 60,
        "stage_seconds_per_epoch": (min(stage), statistics.median(stage), max(stage)) if stage else None,
    }


def format_comparison(new: dict, old: dict | None) -> str:
    def change(key: str) -> str:
        if not old or not old.get(key):
            return ""
        return f"  (was {old[key]:.3f}, {100 * (new[key] / old[key] - 1):+.1f} %)"

    lines = [f"model version {new['version']}" + (f" (was {old['version']})" if old else "")]
    for key in ("close_mm", "far_mm", "pooled_close_mm", "pooled_far_mm", "pooled_mae_mm", "accuracy",
                "min_link_accuracy", "max_error_mm", "ratio", "worst_close_mm", "first_close_mm"):
        if new[key] is not None:
            lines.append(f"  {key:<22} {new[key]:.4f}{change(key)}")
    lines.append(f"  worst / first link     {new['worst_link']} / {new['first_link']}")
    if new["jacobian_cosine_median"] is not None:
        lines.append(f"  dd/dq cosine median    {new['jacobian_cosine_median']:.4f}")
    if new["iou_range"]:
        lines.append(f"  isosurface IoU         {new['iou_range'][0]:.3f}-{new['iou_range'][1]:.3f}")
    lines.append("  close RMSE by link (mm): " + ", ".join(
        f"{name.rsplit('_', 1)[-1]} {value:.2f}" for name, value in new["close_by_link_mm"].items()))
    return "\n".join(lines)


def format_training(stage: dict) -> str:
    first, last = stage["epochs"]
    if last <= first:
        return f"stage: no epochs beyond the committed log's {first}"
    lines = [f"stage: epochs {first + 1}-{last} (stopped by {stage['stop_reason']}), best at "
             f"{stage['best_epoch']}: train / val objective {stage['train_objective_mm']:.3f} / "
             f"{stage['val_objective_mm']:.3f} mm",
             f"  {stage['stage_minutes']:.0f} min of training ({stage['stage_wall_minutes']:.0f} min "
             f"wall), {stage['total_train_minutes']:.0f} min in all"]
    if stage["stage_seconds_per_epoch"]:
        low, median, high = stage["stage_seconds_per_epoch"]
        lines.append(f"  seconds an epoch: {low:.0f}-{high:.0f}, median {median:.1f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("k", type=int, help="feature size of the bundled model (64 or 128)")
    parser.add_argument("--run", type=Path,
                        help="training run (default: $RNDF_RUNS/iiwa-rndf-k<K>, RNDF_RUNS=runs)")
    parser.add_argument("--data", type=Path, default=_from_root("data/iiwa-test"), help="held-out set")
    parser.add_argument("--models-dir", type=Path, default=_from_root("rndf/models"))
    parser.add_argument("--reports-dir", type=Path, default=_from_root("docs/models"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--eval-args", default="", help="more rndf-train eval options, one string")
    args = parser.parse_args(argv)

    model_id = f"iiwa-rndf-k{args.k}"
    run = args.run or Path(os.environ.get("RNDF_RUNS") or _from_root("runs")) / model_id
    bundled = args.models_dir / f"{model_id}.safetensors"
    reports = args.reports_dir / model_id
    try:
        check_shippable(run / "best.safetensors", bundled, model_id)
    except ShipError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    previous_report = _read_json(reports / "report.json")
    previous_epochs = continued_epochs(_log_rows(reports / TRAINING_RECORDS["log.csv"]),
                                       _log_rows(run / "log.csv"))

    shutil.copyfile(run / "best.safetensors", bundled)
    status = rndf_train(["eval", "--model", str(bundled), "--data", str(args.data), "--out", str(reports),
                         "--threads", str(args.threads), "--record", *shlex.split(args.eval_args)])
    if status != 0:
        print(f"error: rndf-train eval exited {status}; {bundled} is copied but not recorded",
              file=sys.stderr)
        return status
    for name, record in TRAINING_RECORDS.items():
        shutil.copyfile(run / name, reports / record)
    subprocess.run([sys.executable, str(ROOT / "scripts/link6_recess.py"),
                    *map(str, sorted(args.models_dir.glob("iiwa-*.safetensors"))),
                    "--data", str(args.data), "--threads", str(args.threads)], check=True)

    new_report = json.loads((reports / "report.json").read_text())
    print(format_comparison(figures(new_report), previous_report and figures(previous_report)))
    summary = json.loads((run / "summary.json").read_text())
    print(format_training(training_figures(summary, _log_rows(run / "log.csv"), previous_epochs)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
