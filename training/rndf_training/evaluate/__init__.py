"""Model evaluation: the paper's Table I metrics for any checkpoint on a held-out dataset.

    rndf-train eval --model runs/iiwa-rndf-k64/best.safetensors --data data/iiwa-test

What is computed (all distances in metres inside, reported in mm):

1. **Distance error** per link, over every (q, p) sample of the test set: RMSE for
   *close* points (|d_true| <= 100 mm for that link) and *far* points (|d_true| > 100 mm),
   bias, max absolute error, and the accuracy of classifying "collided" (d < 30 mm,
   predicted vs true). Averages over links come two ways, both reported:
   ``mean_of_links`` (the mean of the per-link RMSEs, what the paper's "avg" column is
   taken to be) and ``pooled`` (one RMSE over every (sample, link) pair of the class).
   The *min over links* (the robot's distance, what a planner checks) gets its own
   accuracy and close RMSE. The ratio worst-link / first-link close RMSE is the
   project's uniformity target (<= 1.5). The RMSE is also broken down by bands of true
   distance (``BAND_EDGES_MM``: deep inside, inside, at the surface, near, close, and three
   far bands), to show where a model errs (the surface, a link's interior, or far away).
2. **Jacobian agreement** dd/dq on a seeded subset of samples: the model's Jacobian
   (:func:`rndf.networks.distance_and_jacobian`) against central finite differences of
   the exact signed distance (float64), per (sample, link) pair with
   2 mm < |d_true| <= 100 mm: cosine similarity and relative error. The exact SDF is not
   differentiable on medial axes, so medians and the 10th percentile are reported as
   well as means. Pairs whose exact Jacobian vanishes (the base link does not move with
   q) are left out and counted.
3. **Isosurfaces**: for a few test configurations, the model's zero level of the
   min-over-links distance by marching cubes on a grid over the posed robot's bounding
   box, with the voxel IoU of the model's and the exact inside sets on that grid.

The functions here compute; :mod:`rndf_training.plots` draws and :func:`write_outputs`
writes ``report.md``, ``report.json`` and the two figures. The metric functions take
predictions directly (:func:`distance_metrics`), so any model, or none, can be scored.

Modules, one job each: :mod:`~rndf_training.evaluate.metrics` (1., Table I),
:mod:`~rndf_training.evaluate.jacobian` (2.), :mod:`~rndf_training.evaluate.isosurface` (3.),
:mod:`~rndf_training.evaluate.inference` (the network on a dataset),
:mod:`~rndf_training.evaluate.loading` (the checkpoint's robot and dataset, checked),
:mod:`~rndf_training.evaluate.evaluation` (all of it for one checkpoint),
:mod:`~rndf_training.evaluate.report` (the outputs), with :mod:`~rndf_training.evaluate.config`,
:mod:`~rndf_training.evaluate.field` and :mod:`~rndf_training.evaluate.stats` beside them.
"""

from __future__ import annotations

from rndf_training.evaluate.config import EvalConfig
from rndf_training.evaluate.evaluation import Evaluation, evaluate_checkpoint
from rndf_training.evaluate.field import GroundTruth
from rndf_training.evaluate.inference import evaluate_distances, predict
from rndf_training.evaluate.isosurface import isosurface_panel, posed_triangles
from rndf_training.evaluate.jacobian import (
    STATIC_JACOBIAN,
    finite_difference_jacobian,
    jacobian_agreement,
    model_jacobian,
    select_jacobian_samples,
)
from rndf_training.evaluate.loading import check_dataset_matches, load_robot_for
from rndf_training.evaluate.metrics import (
    BAND_EDGES_MM,
    CLOSE_M,
    COLLIDE_M,
    PAPER_TABLE_I,
    RATIO_TARGET,
    DistanceAccumulator,
    distance_metrics,
)
from rndf_training.evaluate.report import checkpoint_record, default_out_dir, report_markdown, write_outputs

__all__ = [
    "BAND_EDGES_MM",
    "CLOSE_M",
    "COLLIDE_M",
    "PAPER_TABLE_I",
    "RATIO_TARGET",
    "STATIC_JACOBIAN",
    "DistanceAccumulator",
    "EvalConfig",
    "Evaluation",
    "GroundTruth",
    "check_dataset_matches",
    "checkpoint_record",
    "default_out_dir",
    "distance_metrics",
    "evaluate_checkpoint",
    "evaluate_distances",
    "finite_difference_jacobian",
    "isosurface_panel",
    "jacobian_agreement",
    "load_robot_for",
    "model_jacobian",
    "posed_triangles",
    "predict",
    "report_markdown",
    "select_jacobian_samples",
    "write_outputs",
]
