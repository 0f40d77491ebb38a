"""Isosurfaces: the zero level of the model's min-over-links distance by marching cubes for one
configuration, and the voxel IoU of the model's and the exact inside sets."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from torch import nn

from rndf.robot import RobotDescription
from rndf_training.evaluate.field import GroundTruth
from rndf_training.evaluate.inference import predict

__all__ = ["isosurface_panel", "posed_triangles"]


def posed_triangles(robot: RobotDescription, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The robot's link meshes posed by FK at one configuration.

    q: (m,) -> triangles (T, 3, 3) in the base frame (m), link index per triangle (T,).
    """
    T = robot.forward_kinematics(np.asarray(q, np.float64)[None]).numpy()[0]  # (L, 4, 4)
    tris, index = [], []
    for i, mesh in enumerate(robot.meshes):
        v = mesh.vertices @ T[i, :3, :3].T + T[i, :3, 3]
        tris.append(v[mesh.faces])
        index.append(np.full(len(mesh.faces), i))
    return np.concatenate(tris), np.concatenate(index)


def _exact_inside(ground_truth: GroundTruth, q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """q (m,), points (N, 3) -> (N,) bool: inside any link of the exact field.

    A RobotDistanceField answers from winding numbers alone (points outside a link's box
    are skipped), many times faster than signed distances; other fields fall back to
    min_l d_l < 0."""
    links = getattr(ground_truth, "links", None)
    if links is not None and hasattr(ground_truth, "link_frame_points"):
        p_link = ground_truth.link_frame_points(q[None], points[None])  # (L, 1, N, 3)
        inside = np.zeros(len(points), dtype=bool)
        for index, field in enumerate(links):
            inside |= field.inside(p_link[index, 0])
        return inside
    return ground_truth.signed_distances(q[None], points[None])[0].min(axis=1) < 0


def isosurface_panel(network: nn.Module, robot: RobotDescription, q: np.ndarray, *,
                     ground_truth: GroundTruth | None = None, resolution: int = 80,
                     margin_m: float = 0.05, device: torch.device | str = "cpu",
                     chunk_size: int = 16384) -> dict[str, Any]:
    """Everything one row of isosurface.png needs, for one configuration q (m,).

    The grid is ``resolution`` points per axis over the posed robot's bounding box grown
    by ``margin_m``; the model's min-over-links distance on it gives the zero level by
    marching cubes. With ``ground_truth`` the exact field on the same grid gives the voxel
    IoU of the two inside sets (d < 0).

    Returns a dict: q (m,), limits (3, 2), robot_triangles (T, 3, 3), robot_link (T,),
    model_triangles (T', 3, 3) (empty when the model has no zero level in the box),
    inside_fraction_model, inside_fraction_exact, voxel_iou (None without ground truth),
    seconds.
    """
    from skimage.measure import marching_cubes

    t0 = time.perf_counter()
    q = np.asarray(q, np.float64)
    robot_tris, robot_link = posed_triangles(robot, q)
    lower = robot_tris.reshape(-1, 3).min(0) - margin_m
    upper = robot_tris.reshape(-1, 3).max(0) + margin_m
    axes = [np.linspace(lower[i], upper[i], resolution) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)  # (R^3, 3)
    q_rep = np.broadcast_to(q.astype(np.float32), (len(grid), q.shape[0]))
    pred = predict(network, q_rep, grid.astype(np.float32), device=device, chunk_size=chunk_size)
    volume = pred.min(axis=1).reshape((resolution,) * 3).astype(np.float64)
    spacing = tuple(float(a[1] - a[0]) for a in axes)
    if volume.min() < 0 < volume.max():
        verts, faces, _, _ = marching_cubes(volume, level=0.0, spacing=spacing)
        model_tris = (verts + lower)[faces]
    else:
        model_tris = np.empty((0, 3, 3))
    inside_model = volume < 0
    panel: dict[str, Any] = {
        "q": q, "limits": np.stack([lower, upper], axis=1), "robot_triangles": robot_tris,
        "robot_link": robot_link, "model_triangles": model_tris,
        "inside_fraction_model": float(inside_model.mean()),
        "inside_fraction_exact": None, "voxel_iou": None, "resolution": resolution,
    }
    if ground_truth is not None:
        inside_exact = np.concatenate([
            _exact_inside(ground_truth, q, grid[s:s + 65536]) for s in range(0, len(grid), 65536)
        ]).reshape(volume.shape)
        union = (inside_model | inside_exact).sum()
        panel["inside_fraction_exact"] = float(inside_exact.mean())
        panel["voxel_iou"] = float((inside_model & inside_exact).sum() / union) if union else None
    panel["seconds"] = time.perf_counter() - t0
    return panel
