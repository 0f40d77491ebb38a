"""Exact signed distance: analytic shapes, holes, references (trimesh, python-fcl)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from rndf.meshes import LinkMesh
from rndf_training.ground_truth import LinkDistanceField, RobotDistanceField
from rndf_training.reference_checks import check_ground_truth


def _box_field(extents=(0.2, 0.1, 0.4), drop_faces=0) -> LinkDistanceField:
    box = trimesh.creation.box(extents=extents).subdivide().subdivide()
    faces = box.faces[drop_faces:]
    mesh = LinkMesh("box", np.asarray(box.vertices, float), np.asarray(faces, np.int64),
                    ("box",), watertight=drop_faces == 0, n_bodies=1)
    return LinkDistanceField(mesh)


def _box_sdf(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Analytic signed distance to an axis-aligned box centred at the origin."""
    q = np.abs(points) - half
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    return outside + inside


def test_box_matches_analytic_sdf():
    half = np.array([0.1, 0.05, 0.2])
    points = np.random.default_rng(0).uniform(-0.4, 0.4, (20000, 3))
    ours = _box_field().signed_distance(points)
    np.testing.assert_allclose(ours, _box_sdf(points, half), atol=1e-12)
    assert (ours < 0).any() and (ours > 0).any()


def test_sign_survives_a_small_hole():
    half = np.array([0.1, 0.05, 0.2])
    field = _box_field(drop_faces=2)  # two small triangles missing from one face
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.4, 0.4, (20000, 3))
    truth = _box_sdf(points, half)
    ours = field.signed_distance(points)
    away = np.abs(truth) > 0.01
    assert np.array_equal(np.sign(ours[away]), np.sign(truth[away]))


def test_robot_field_shapes_and_paired_equals_cloud(iiwa):
    field = RobotDistanceField(iiwa)
    rng = np.random.default_rng(2)
    q = iiwa.sample_q(3, rng)
    cloud = rng.uniform(-0.5, 0.5, (3, 50, 3)) + [0, 0, 0.5]
    d = field.signed_distances(q, cloud)
    assert d.shape == (3, 50, 8)
    paired = field.signed_distances(np.repeat(q, 50, axis=0), cloud.reshape(-1, 1, 3))
    np.testing.assert_array_equal(paired.reshape(3, 50, 8), d)
    assert field.signed_distances(q, np.empty((3, 0, 3))).shape == (3, 0, 8)
    assert field.signed_distances(np.empty((0, 7)), np.empty((0, 5, 3))).shape == (0, 5, 8)


def test_robot_field_rejects_bad_input(iiwa):
    field = RobotDistanceField(iiwa)
    q = np.zeros((2, 7))
    points = np.zeros((2, 4, 3))
    bad_points = points.copy()
    bad_points[1, 2, 0] = np.inf
    with pytest.raises(ValueError, match="points contains NaN or infinite"):
        field.signed_distances(q, bad_points)
    bad_q = q.copy()
    bad_q[0, 0] = np.nan
    with pytest.raises(ValueError, match="q contains NaN"):
        field.signed_distances(bad_q, points)
    with pytest.raises(ValueError, match=r"points must have shape \(2, P, 3\)"):
        field.signed_distances(q, np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match=r"q must have shape \(C, 7\)"):
        field.signed_distances(np.zeros((2, 6)), points)


def test_origin_is_inside_the_base(iiwa):
    field = RobotDistanceField(iiwa)
    d = field.signed_distances(np.zeros((1, 7)), np.array([[[0.0, 0.0, 0.05]]]))
    assert d[0, 0, 0] < 0  # inside link 0
    assert (d[0, 0, 2:] > 0).all()


@pytest.mark.parametrize("robot_name, points", [("iiwa", 400), ("allegro", 210)])
def test_matches_trimesh_and_fcl(robot_name, points, request):
    robot = request.getfixturevalue(robot_name)
    report = check_ground_truth(robot, n_configs=2, n_points=points, rng=np.random.default_rng(3))
    for row in report["links"]:
        assert row["disagreements_where_exact_winding_number_sides_with_trimesh"] == 0, row
        assert row["sign_agreement_trimesh"] > 0.999, row
        assert row["max_abs_diff_fcl_m"] < 1e-6, row
        assert row["inside"] > 0 and row["outside_points_fcl"] > 0, row
