"""The evaluation's outputs: report.md, report.json, the two figures, and the compact accuracy
record stored in a checkpoint."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from rndf.networks import NetworkConfig
from rndf_training.evaluate.evaluation import Evaluation
from rndf_training.evaluate.stats import json_float

__all__ = ["RATIO_SHOWN_UP_TO_MM", "checkpoint_record", "default_out_dir", "report_markdown", "write_outputs"]

# The worst / first link ratio of close RMSEs is shown only while the close RMSE (mean of links)
# is at most this: about the paper's least accurate baseline (N-JSDF, 8.4 mm close, Table I).
# Beyond it the model is not yet a distance function to within a centimetre, and a ratio of its
# links' errors (a 1-epoch model 200 mm off on every link scores about 1) says nothing of how
# evenly accurate it is.
RATIO_SHOWN_UP_TO_MM = 10.0


def _fmt(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def report_markdown(results: dict[str, Any], targets: bool = False) -> str:
    """The report as markdown: header lines, the Table I style distance table, the
    min-over-links line, the Jacobian table and the isosurface table; with ``targets``, the
    model judged against this project's targets (``rndf-train eval --targets``) too."""
    lines = (_header_lines(results) + _distance_lines(results) + _jacobian_lines(results)
             + _isosurface_lines(results) + (_target_lines(results) if targets else []))
    return "\n".join(lines) + "\n"


def _header_lines(results: dict[str, Any]) -> list[str]:
    """The title and what was evaluated on what, where, and how fast."""
    m, ds, dist, t = results["model"], results["dataset"], results["distance"], results["timing"]
    net = m["network"]
    arch = net["arch"] if net["arch"] == "composite" else NetworkConfig.from_dict(net).describe()
    held = {True: "held out (not the training set)", False: "THE TRAINING SET (not held out)",
            None: "training set unknown"}[ds["held_out"]]
    if ds.get("same_seed_as_training"):
        held = "SAME SEED AS THE TRAINING SET (its shards may repeat training samples)"
    sps = t.get("samples_per_s")
    return [
        f"# Evaluation of {m['model_id']} {m['model_version']}",
        "",
        f"- model: `{m['path']}`, {arch}, {m['parameters']:,} parameters, robot {m['robot']} "
        f"(URDF sha256 {m['urdf_sha256'][:12]})",
        f"- test data: `{ds['path']}`, manifest sha256 {ds['manifest_sha256'][:12]}, seed {ds['seed']}, "
        f"{ds['n_configs']} configurations x {ds['points_per_config']} points = {ds['n_samples']:,} "
        f"samples; {held}",
        f"- device: {results['device']} ({results['hardware']}), {results['dtype']}, chunks of "
        f"{results['settings']['chunk_size']}; inference {t['inference_seconds']:.3f} s = "
        + (f"{sps:,.0f} samples/s ({t['us_per_sample']:.2f} us/sample, all links)" if sps else "n/a")
        + f"; evaluation total {t['total_seconds']:.1f} s"
        + "".join(f", {label} {t[key]:.1f} s" for key, label in
                  (("jacobian_seconds", "Jacobians"), ("isosurface_seconds", "isosurfaces"))
                  if t.get(key) is not None),
        f"- close: |d_true| <= {dist['close_threshold_mm']:g} mm, far: > {dist['close_threshold_mm']:g} mm; "
        f"accuracy: collided = d < {dist['collision_threshold_mm']:g} mm, predicted vs true",
        "",
    ]


def _distance_lines(results: dict[str, Any]) -> list[str]:
    """The Table I style distance table, the worst / first link ratio, the bands of true
    distance and the paper's figures."""
    dist = results["distance"]
    lines = [
        "## Distance error (mm)",
        "",
        "| link | close n | RMSE close | RMSE far | bias | max abs err | max abs err close "
        "| accuracy | missed collisions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in dist["per_link"]:
        lines.append(
            f"| {r['link']} | {r['n_close']} | {_fmt(r['rmse_close_mm'])} | {_fmt(r['rmse_far_mm'])} "
            f"| {_fmt(r['bias_mm'])} | {_fmt(r['max_abs_error_mm'])} | {_fmt(r['max_abs_error_close_mm'])} "
            f"| {_fmt(r['accuracy'], 3)} | {r['false_free']} / {r['collided_true']} |")
    mo, po, mn = dist["mean_of_links"], dist["pooled"], dist["min_over_links"]
    lines += [
        f"| **mean of links** | | {_fmt(mo['rmse_close_mm'])} | {_fmt(mo['rmse_far_mm'])} | | "
        f"{_fmt(dist['max_abs_error_mm'])} | | {_fmt(mo['accuracy'], 3)} | |",
        f"| **pooled** | {po['n_close']} | {_fmt(po['rmse_close_mm'])} | {_fmt(po['rmse_far_mm'])} | | "
        f"{_fmt(dist['max_abs_error_mm'])} | | {_fmt(po['accuracy'], 3)} | |",
        f"| **min over links** | {mn['n_close']} | {_fmt(mn['rmse_close_mm'])} | | | | | "
        f"{_fmt(mn['accuracy'], 3)} | {mn['false_free']} / {mn['collided_true']} |",
        "",
        "*mean of links*: the mean of the per-link RMSEs (the paper's \"avg\"); *pooled*: one RMSE "
        "over every (sample, link) pair; *min over links*: the robot's distance min_l d_l "
        "(accuracy per sample). Missed collisions: truly collided, predicted free / truly collided.",
    ]
    lines.append("\n" + _ratio_line(dist))
    bands = dist.get("by_band")
    if bands:
        lines += ["", "### RMSE by true distance (mm)", "",
                  "| link | " + " | ".join(f"d {b}" for b in bands["labels"]) + " |",
                  "|---|" + "---|" * len(bands["labels"])]
        for r in bands["per_link"] + [{"link": "**pooled**", **bands["pooled"]}]:
            lines.append(f"| {r['link']} | " + " | ".join(_fmt(x) for x in r["rmse_mm"]) + " |")
        lines.append("\nBands of the true signed distance d (mm, negative inside); "
                     "the samples per band are in report.json.")
    paper = results.get("paper_table_i")
    if paper:
        lines.append(f"\nThe paper's Table I for this architecture (its own test set): avg RMSE close / far "
                     f"{paper['rmse_close_mm']} / {paper['rmse_far_mm']} mm, link 1 close "
                     f"{paper['link_1_close_mm']}, link 8 close {paper['link_8_close_mm']}, accuracy "
                     f"{paper['accuracy']}, {paper['parameters']:,} parameters.")
    return lines


def _ratio_shown(dist: dict[str, Any]) -> tuple[bool, str]:
    """Whether the worst / first link ratio means something here, and if not, why."""
    ratio, close = dist["close_rmse_ratio"], dist["mean_of_links"]["rmse_close_mm"]
    if ratio["value"] is None:
        return False, "n/a (no close points on the first link)"
    if close is None or close > RATIO_SHOWN_UP_TO_MM:
        return False, (f"not shown: the close RMSE (mean of links) is {_fmt(close)} mm, above "
                       f"{RATIO_SHOWN_UP_TO_MM:g} mm, where a ratio of the links' errors says nothing")
    return True, ""


def _ratio_line(dist: dict[str, Any]) -> str:
    """The worst / first link close RMSE, where it means something; no verdict."""
    shown, why = _ratio_shown(dist)
    if not shown:
        return f"Worst / first link close RMSE: {why}"
    ratio = dist["close_rmse_ratio"]
    return (f"Worst / first link close RMSE: {ratio['worst_link']} / {ratio['first_link']} = "
            f"{ratio['value']:.2f}")


def _target_lines(results: dict[str, Any]) -> list[str]:
    """This project's targets and the model against them (asked for with --targets)."""
    dist = results["distance"]
    ratio = dist["close_rmse_ratio"]
    shown, why = _ratio_shown(dist)
    if shown:
        verdict = f"{ratio['value']:.2f}: " + ("met" if ratio["value"] <= ratio["target"] else "NOT met")
    else:
        verdict = "not judged: " + why.removeprefix("not shown: ")
    return ["", "## This project's targets (--targets)", "",
            f"- worst / first link close RMSE <= {ratio['target']:g} (uniform accuracy over the links): "
            + verdict]


def _jacobian_lines(results: dict[str, Any]) -> list[str]:
    """The Jacobian table, where the evaluation checked the Jacobians."""
    lines: list[str] = []
    jac = results.get("jacobian")
    if jac:
        lines += [
            "",
            "## Jacobian dd/dq against finite differences of the exact SDF",
            "",
            f"{jac['samples']} samples (seed {jac['seed']}), central differences h = {jac['h_rad']:g} rad "
            f"in float64, pairs with {jac['band_mm'][0]:g} < |d_true| <= {jac['band_mm'][1]:g} mm; "
            f"{jac['static_pairs']} pairs left out because the link does not move with q. "
            "The exact SDF has kinks on medial axes: read the medians and p10.",
            "",
            "| link | pairs | cosine median | cosine mean | cosine p10 | cosine > 0.9 "
            "| rel. error median | rel. error mean | abs. error median (mm/rad) | median ‖J_fd‖ (mm/rad) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in [*jac["per_link"], {"link": "**all**", "pairs": jac["pairs"], **jac["overall"]}]:
            c, e = r["cosine"], r["relative_error"]
            lines.append(f"| {r['link']} | {r['pairs']} | {_fmt(c['median'], 4)} | {_fmt(c['mean'], 4)} "
                         f"| {_fmt(c['p10'], 4)} | {_fmt(r['cosine_above_0_9'], 3)} "
                         f"| {_fmt(e['median'], 3)} | {_fmt(e['mean'], 3)} "
                         f"| {_fmt(r['abs_error_mm_per_rad']['median'], 1)} "
                         f"| {_fmt(r['fd_norm_mm_per_rad']['median'], 1)} |")
        lines.append("\nRelative errors are large where ‖J_fd‖ is small (points near the joint axis of "
                     "a nearly symmetric link): read their median and the absolute error.")
    return lines


def _isosurface_lines(results: dict[str, Any]) -> list[str]:
    """The isosurface table, where the evaluation drew isosurfaces."""
    lines: list[str] = []
    if results.get("isosurface"):
        lines += ["", "## Isosurfaces (isosurface.png)", "",
                  "Zero level of the model's min-over-links distance by marching cubes; voxel IoU of "
                  "the inside sets (d < 0) of model and exact field on the same grid.", "",
                  "| test configuration | grid | model triangles | inside fraction model / exact "
                  "| voxel IoU |",
                  "|---|---|---|---|---|"]
        for r in results["isosurface"]:
            lines.append(f"| {r['config_index']} | {r['resolution']}^3 | {r['model_triangles']} | "
                         f"{_fmt(r['inside_fraction_model'], 4)} / {_fmt(r['inside_fraction_exact'], 4)} "
                         f"| {_fmt(r['voxel_iou'], 3)} |")
    return lines


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return json_float(obj)
    return obj


def checkpoint_record(results: dict[str, Any]) -> dict[str, Any]:
    """The compact accuracy record (metres) stored in a checkpoint and served by GetModel."""
    distance = results["distance"]
    mm = 1e-3

    def metres(x: float | None) -> float | None:
        return None if x is None else x * mm

    record = {
        "rmse_m": metres(distance["pooled"]["rmse_mm"]),
        "mae_m": metres(distance["pooled"]["mae_mm"]),
        "rmse_close_m": metres(distance["mean_of_links"]["rmse_close_mm"]),
        "rmse_far_m": metres(distance["mean_of_links"]["rmse_far_mm"]),
        "max_abs_error_m": metres(distance["max_abs_error_mm"]),
        "accuracy": distance["mean_of_links"]["accuracy"],
        "num_samples": results["dataset"]["n_samples"],
        "dataset": results["dataset"]["manifest_sha256"],
        "dataset_seed": results["dataset"]["seed"],
        "close_threshold_m": distance["close_threshold_mm"] * mm,
        "evaluated": results["created"],
    }
    for row in distance["per_link"]:
        record[f"{row['link']}_rmse_close_m"] = metres(row["rmse_close_mm"])
    return record


def default_out_dir(model: str | os.PathLike) -> Path:
    """``<model dir>/<model stem>-eval``."""
    model = Path(model)
    return model.with_name(f"{model.stem}-eval")


def write_outputs(evaluation: Evaluation, out: str | os.PathLike, targets: bool = False) -> dict[str, str]:
    """Write report.md (with ``targets``, judged against this project's targets),
    report.json, error_per_link.png and (with panels) isosurface.png into ``out``; returns
    {name: path}. report.json records the paths too."""
    from rndf_training import plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = evaluation.results
    paths = {"report_md": out / "report.md", "report_json": out / "report.json",
             "error_per_link_png": out / "error_per_link.png"}
    t0 = time.perf_counter()
    plots.plot_error_per_link(results, paths["error_per_link_png"])
    if evaluation.iso_panels:
        paths["isosurface_png"] = out / "isosurface.png"
        plots.plot_isosurfaces(evaluation.iso_panels, paths["isosurface_png"],
                               link_names=results["dataset"]["link_names"],
                               max_triangles=results["settings"]["iso_max_triangles"],
                               title=results["model"]["model_id"])
    results["timing"]["plot_seconds"] = time.perf_counter() - t0
    results["files"] = {k: str(v) for k, v in paths.items()}
    paths["report_md"].write_text(report_markdown(results, targets=targets))
    tmp = paths["report_json"].with_name("report.json.tmp")
    tmp.write_text(json.dumps(_json_safe(results), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, paths["report_json"])
    return {k: str(v) for k, v in paths.items()}
