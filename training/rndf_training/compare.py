"""The paper's Table I for several evaluated models side by side (``rndf-train compare``).

    rndf-train compare runs/a/eval/report.json runs/b/eval/report.json --out table.md

Each input is a ``report.json`` from ``rndf-train eval``. The training budget of each model
(the scheduled epochs and samples, batch, learning rate, sampling, time, hardware) is read from
the training record in its checkpoint, so that a reader can see whether the models were trained
alike; the table says so when the datasets, evaluation sets or budgets differ. The budget is the
schedule a run was given, not the epoch its best checkpoint came from. The paper's figures for
each architecture are given beside ours.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rndf.checkpoint import CheckpointError, read_metadata
from rndf_training.thresholds import CLOSE_M

__all__ = ["comparison_markdown", "load_rows"]

_ARCH_NAMES = {"rndf": "RNDF", "multihead": "Multi-head MLP", "njsdf": "Neural-JSDF"}


def load_rows(report_paths: list[str | Path]) -> list[dict[str, Any]]:
    """One row per report: its figures and the training record of its checkpoint."""
    rows = []
    for path in report_paths:
        try:
            report = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: not a readable rndf-train eval report.json ({e})") from e
        if report.get("format") != "rndf-evaluation":
            raise ValueError(f"{path}: not an rndf-train eval report (format {report.get('format')!r})")
        model = report["model"]
        try:
            training = read_metadata(model["path"]).get("training") or {}
        except CheckpointError:  # the checkpoint moved: the table still has the figures
            training = {}
        config = training.get("config", {})
        scheduled_samples = (config.get("epoch_samples") or 0) * (config.get("epochs") or 0)
        network = model["network"]
        distance = report["distance"]
        per_link = distance["per_link"]
        rows.append({
            "report": str(path),
            "model_id": model["model_id"],
            "arch": network["arch"],
            "k": network.get("k") if network["arch"] == "rndf" else None,
            "parameters": model["parameters"],
            "epochs": config.get("epochs"),  # the schedule: what the comparison holds equal
            "best_epoch": training.get("epochs_done"),  # the epoch the checkpoint was saved at
            "scheduled_samples": scheduled_samples or None,
            "sampling": _sampling(config),
            "train_minutes": (training["train_seconds"] / 60) if "train_seconds" in training else None,
            "hardware": training.get("hardware"),
            "batch_size": config.get("batch_size"),
            "lr": config.get("lr"),
            "training_dataset": model.get("training_dataset_sha256"),
            "test_dataset": report["dataset"]["manifest_sha256"],
            "rmse_close_mm": distance["mean_of_links"]["rmse_close_mm"],
            "rmse_far_mm": distance["mean_of_links"]["rmse_far_mm"],
            "link_1_close_mm": per_link[0]["rmse_close_mm"],
            "link_last_close_mm": per_link[-1]["rmse_close_mm"],
            "worst_over_first": distance["close_rmse_ratio"]["value"],
            "accuracy": distance["mean_of_links"]["accuracy"],
            "min_link_accuracy": min(r["accuracy"] for r in per_link),
            "max_abs_error_mm": distance["max_abs_error_mm"],
            "jacobian_cosine_median": report["jacobian"]["overall"]["cosine"]["median"],
            "iso_iou_mean": (sum(i["voxel_iou"] for i in report["isosurface"]) / len(report["isosurface"])
                             if report.get("isosurface") else None),
            "paper": report.get("paper_table_i"),
        })
    return rows


def _sampling(config: dict[str, Any]) -> str | None:
    """How the training samples were drawn, when not uniformly (``--oversample-links``)."""
    links = config.get("oversample_links") or []
    if not links:
        return None
    return f"links {','.join(str(i) for i in links)} drawn {config.get('oversample_factor')}x"


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _name(row: dict[str, Any]) -> str:
    name = _ARCH_NAMES.get(row["arch"], row["arch"])
    return f"{name} K={row['k']}" if row["k"] else name


def comparison_markdown(rows: list[dict[str, Any]], title: str = "Architecture comparison") -> str:
    lines = [f"# {title}", ""]
    notes = []
    for key, what in (("training_dataset", "training sets"), ("test_dataset", "evaluation sets")):
        if len({r[key] for r in rows}) > 1:
            notes.append(f"**The models were not evaluated alike: their {what} differ.**")
    budgets_differ = len({(r["epochs"], r["scheduled_samples"], r["batch_size"], r["lr"]) for r in rows}) > 1
    if budgets_differ:
        notes.append("**The training budgets differ** (scheduled epochs, samples, batch or learning rate; "
                     "each row's training column gives its own).")
    if len({r["sampling"] for r in rows}) > 1:
        notes.append("**The training samples were drawn differently** (each row's training column "
                     "says how, where not uniformly).")
    if not notes:
        r = rows[0]
        notes.append(
            f"Same training set (manifest {str(r['training_dataset'])[:12]}), same evaluation set "
            f"({str(r['test_dataset'])[:12]}), same budget: {r['epochs']} epochs, "
            f"{_fmt(r['scheduled_samples'], ',')} samples, batch {r['batch_size']}, peak learning "
            f"rate {r['lr']}.")
    lines += notes + [
        "",
        f"RMSE in mm, mean over links; close: |d| <= {CLOSE_M * 1e3:g} mm. Accuracy: d < 30 mm classified "
        "right (collided vs free). First link: the base (our link 0, the paper's link 1). "
        "Paper: Chen et al., Table I.",
        "",
        "| model | parameters | close / far RMSE | first link close | last link close | worst / first link "
        "| accuracy (min link) | max error | dd/dq cosine (median) | isosurface IoU | training "
        "| paper: close / far, first / last link, accuracy |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = r["paper"]
        paper_text = (f"{paper['rmse_close_mm']} / {paper['rmse_far_mm']}, {paper['link_1_close_mm']} / "
                      f"{paper['link_8_close_mm']}, {paper['accuracy']}") if paper else "-"
        settings = f"batch {r['batch_size']}, peak learning rate {r['lr']}, " if budgets_differ else ""
        sampling = f"{r['sampling']}, " if r["sampling"] else ""
        training = (f"{r['epochs']} epochs, best at {r['best_epoch']} after "
                    f"{_fmt(r['train_minutes'], '.0f')} min, {settings}{sampling}{r['hardware']}"
                    if r["epochs"] is not None else "-")
        lines.append(
            f"| {_name(r)} (`{r['model_id']}`) | {r['parameters']:,} | {r['rmse_close_mm']:.2f} / "
            f"{r['rmse_far_mm']:.2f} | {r['link_1_close_mm']:.2f} | {r['link_last_close_mm']:.2f} | "
            f"{r['worst_over_first']:.2f} | {r['accuracy']:.3f} ({r['min_link_accuracy']:.3f}) | "
            f"{r['max_abs_error_mm']:.1f} | {r['jacobian_cosine_median']:.3f} | "
            f"{_fmt(r['iso_iou_mean'], '.2f')} | {training} | {paper_text} |")
    best = min(rows, key=lambda r: r["rmse_close_mm"])
    lines += ["", f"Lowest close RMSE: {_name(best)} ({best['rmse_close_mm']:.2f} mm)."]
    ours = next((r for r in rows if r["arch"] == "rndf"), None)
    for other in rows:
        if ours is None or other["arch"] == "rndf":
            continue
        ratio = other["rmse_close_mm"] / ours["rmse_close_mm"]
        line = f"{_name(other)} / {_name(ours)} close RMSE: {ratio:.2f}x"
        if other["paper"] and ours["paper"]:
            line += f" (paper: {other['paper']['rmse_close_mm'] / ours['paper']['rmse_close_mm']:.2f}x)"
        lines.append(line)
    return "\n".join(lines) + "\n"
