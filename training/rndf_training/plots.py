"""Figures of an evaluation (matplotlib, Agg backend; no pyplot state, no display).

    plot_error_per_link(results, "error_per_link.png")   # results of evaluate.evaluate_checkpoint
    plot_isosurfaces(panels, "isosurface.png")           # evaluate.isosurface_panel dicts

Figures only: every number drawn here was computed in :mod:`rndf_training.evaluate`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["error_per_link_figure", "plot_error_per_link", "plot_isosurfaces"]

logger = logging.getLogger(__name__)

_LIGHT = np.array([0.4, -0.5, 0.77])  # shading direction (unit-ish), base frame
_VIEW = {"elev": 20.0, "azim": -60.0}


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)  # Agg whatever the global backend is
    return fig


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)


def plot_error_per_link(results: dict[str, Any], path: str | os.PathLike) -> None:
    """Write :func:`error_per_link_figure` to ``path``."""
    error_per_link_figure(results).savefig(path)
    logger.info("wrote %s", path)


def _top(*values: Any) -> float:
    """The top of a bar axis from 0: the largest finite value and 15 % for the figures above
    the bars (1 where there is nothing to draw)."""
    finite = [float(v) for x in values if x is not None for v in np.ravel(x) if np.isfinite(v)]
    top = max(finite, default=0.0)
    return top * 1.15 if top > 0 else 1.0


def error_per_link_figure(results: dict[str, Any]) -> Figure:
    """Grouped bars of close and far RMSE (mm) per link, and below them the share of samples
    each link misclassifies as collided or free (1 - accuracy, %), with the min over links as
    a line. Both panels' bars start at 0; the legends sit beside the panels, never on a bar.

    results: the dict of :func:`rndf_training.evaluate.evaluate_checkpoint` (uses
    results["distance"] and results["model"]["model_id"]).
    """
    dist = results["distance"]
    rows = dist["per_link"]
    names = [r["link"] for r in rows]
    close = np.array([_num(r["rmse_close_mm"]) for r in rows])
    far = np.array([_num(r["rmse_far_mm"]) for r in rows])
    wrong = 100.0 * (1.0 - np.array([_num(r["accuracy"]) for r in rows]))  # (L,) % misclassified
    x = np.arange(len(rows))
    w = 0.38

    fig = _new_figure(max(7.5, 0.8 * len(rows) + 4.5), 6.5)
    fig.set_layout_engine("constrained")
    ax, ax_acc = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax.bar(x - w / 2, np.nan_to_num(close), w, label=f"close (|d| <= {dist['close_threshold_mm']:g} mm)",
           color="#1f77b4")
    ax.bar(x + w / 2, np.nan_to_num(far), w, label="far", color="#ff7f0e")
    for xs, vals in ((x - w / 2, close), (x + w / 2, far)):
        for xi, v in zip(xs, vals):
            ax.annotate("n/a" if not np.isfinite(v) else f"{v:.2f}", (xi, 0 if not np.isfinite(v) else v),
                        ha="center", va="bottom", fontsize=7, xytext=(0, 1), textcoords="offset points")
    mean = dist["mean_of_links"]
    if mean["rmse_close_mm"] is not None:
        ax.axhline(mean["rmse_close_mm"], color="#1f77b4", ls="--", lw=0.8,
                   label=f"mean of links, close {mean['rmse_close_mm']:.2f}")
    if mean["rmse_far_mm"] is not None:
        ax.axhline(mean["rmse_far_mm"], color="#ff7f0e", ls="--", lw=0.8,
                   label=f"mean of links, far {mean['rmse_far_mm']:.2f}")
    ax.set_ylim(0, _top(close, far, mean["rmse_close_mm"], mean["rmse_far_mm"]))
    ax.set_ylabel("RMSE (mm)")
    ax.set_title(f"{results['model']['model_id']}: distance error per link")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.grid(axis="y", alpha=0.3)

    ax_acc.bar(x, np.nan_to_num(wrong), 0.6, color="#2ca02c")
    for xi, v in zip(x, wrong):
        if np.isfinite(v):
            ax_acc.annotate(f"{v:.2f}", (xi, v), ha="center", va="bottom", fontsize=7, xytext=(0, 1),
                            textcoords="offset points")
    mn = dist["min_over_links"]["accuracy"]
    if mn is not None:
        ax_acc.axhline(100.0 * (1.0 - mn), color="k", ls="--", lw=0.8,
                       label=f"min over links {100.0 * (1.0 - mn):.2f} %\n(accuracy {mn:.3f})")
        ax_acc.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax_acc.set_ylim(0, _top(wrong, None if mn is None else 100.0 * (1.0 - mn)))
    ax_acc.set_ylabel(f"misclassified (%)\ncollided: d < {dist['collision_threshold_mm']:g} mm")
    ax_acc.set_xticks(x)
    ax_acc.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    ax_acc.grid(axis="y", alpha=0.3)
    return fig


def _shade(triangles: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Lambert-like shading: triangles (T, 3, 3), colors (T, 3) RGB -> (T, 4) RGBA."""
    n = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(norm > 0, norm, 1.0)
    light = _LIGHT / np.linalg.norm(_LIGHT)
    k = 0.35 + 0.65 * np.abs(n @ light)
    return np.concatenate([colors * k[:, None], np.ones((len(k), 1))], axis=1)


def _decimate(n: int, max_triangles: int, seed: int = 0) -> np.ndarray:
    """Indices of at most max_triangles of n triangles (a fixed random subset)."""
    if n <= max_triangles:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, max_triangles, replace=False))


def _draw(ax, triangles: np.ndarray, rgba: np.ndarray, limits: np.ndarray) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if len(triangles):
        ax.add_collection3d(Poly3DCollection(triangles, facecolors=rgba, edgecolors="none",
                                             linewidths=0.0))
    # a cube around the box: equal scale on every axis
    centre, half = limits.mean(axis=1), 0.5 * float((limits[:, 1] - limits[:, 0]).max())
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.view_init(**_VIEW)
    ax.set_xlabel("x (m)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)
    ax.set_zlabel("z (m)", fontsize=7)
    ax.tick_params(labelsize=6)


def plot_isosurfaces(panels: Sequence[dict[str, Any]], path: str | os.PathLike, *,
                     link_names: Sequence[str] | None = None, max_triangles: int = 20000,
                     title: str = "") -> None:
    """One row per configuration: left the exact link meshes posed by FK (one colour per
    link), right the model's zero-level isosurface of min-over-links distance; same
    view and axis limits in both.

    panels: :func:`rndf_training.evaluate.isosurface_panel` dicts (robot_triangles (T, 3, 3),
    robot_link (T,), model_triangles (T', 3, 3), limits (3, 2), q (m,), ...).
    Panels with more than ``max_triangles`` triangles are drawn from a fixed random subset.
    """
    import matplotlib as mpl

    if not panels:
        raise ValueError("no isosurface panels to plot")
    cmap = mpl.colormaps["tab10"]
    fig = _new_figure(10.0, 4.6 * len(panels))
    for row, panel in enumerate(panels):
        limits = np.asarray(panel["limits"], np.float64)
        robot_tris = np.asarray(panel["robot_triangles"])
        link = np.asarray(panel["robot_link"])
        keep = _decimate(len(robot_tris), max_triangles, seed=row)
        colors = np.asarray([cmap(i % 10)[:3] for i in link[keep]])
        ax = fig.add_subplot(len(panels), 2, 2 * row + 1, projection="3d")
        _draw(ax, robot_tris[keep], _shade(robot_tris[keep], colors), limits)
        q_text = ", ".join(f"{v:.2f}" for v in panel["q"])
        ax.set_title(f"exact meshes (FK), test config {panel.get('config_index', row)}\n"
                     f"q = [{q_text}]", fontsize=8)

        model_tris = np.asarray(panel["model_triangles"])
        keep = _decimate(len(model_tris), max_triangles, seed=row)
        colors = np.tile([0.55, 0.6, 0.75], (len(keep), 1))
        ax = fig.add_subplot(len(panels), 2, 2 * row + 2, projection="3d")
        _draw(ax, model_tris[keep], _shade(model_tris[keep], colors) if len(keep) else colors, limits)
        iou = panel.get("voxel_iou")
        detail = f"voxel IoU {iou:.3f}" if iou is not None else ""
        if not len(model_tris):
            detail = "no zero level in the grid box"
        ax.set_title(f"model: min over links d = 0 ({panel['resolution']}^3 grid)\n{detail}",
                     fontsize=8)
    if link_names:
        from matplotlib.patches import Patch

        handles = [Patch(color=cmap(i % 10), label=n) for i, n in enumerate(link_names)]
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 4), fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10, y=1 - 0.1 / (4.6 * len(panels)), va="top")
    # tight_layout does not handle 3-D axes well: fixed margins instead
    height = 4.6 * len(panels)  # inches; margins for the legend and the title
    fig.subplots_adjust(left=0.02, right=0.96, bottom=(0.7 if link_names else 0.2) / height,
                        top=1 - (0.75 if title else 0.3) / height,
                        wspace=0.08, hspace=0.25)
    fig.savefig(path)
    logger.info("wrote %s", path)
