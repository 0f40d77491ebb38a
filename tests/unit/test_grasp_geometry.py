"""rndf_grasp geometry: outward normals of the primitives, even surface samples, interior
points inside, smooth max, force closure against known cases."""

from __future__ import annotations

import numpy as np
import pytest

from rndf_grasp.closure import force_closure
from rndf_grasp.meshes import box_mesh, cylinder_mesh, interior_points, sample_surface, sphere_mesh
from rndf_grasp.planner import smooth_max


@pytest.mark.parametrize(
    "mesh", [sphere_mesh(0.05), box_mesh(np.array([0.1, 0.06, 0.04])), cylinder_mesh(0.03, 0.1)]
)
def test_primitives_have_outward_normals_and_even_samples(mesh):
    _, normals = mesh.face_areas_normals()
    centres = mesh.vertices[mesh.faces].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", centres, normals) > 0)
    rng = np.random.default_rng(0)
    points, point_normals = sample_surface(mesh, 300, rng)
    assert points.shape == (300, 3) and np.allclose(np.linalg.norm(point_normals, axis=1), 1)
    gaps = np.sort(np.linalg.norm(points[:, None] - points[None], axis=-1), axis=1)[:, 1]
    assert gaps.max() < 3 * np.median(gaps)  # farthest-point thinning: no clumps, no holes
    inside = interior_points(points, point_normals)
    assert len(inside) > 50
    low, high = mesh.bounds
    assert np.all((inside > low) & (inside < high))


def test_sphere_samples_lie_on_the_sphere():
    points, normals = sample_surface(sphere_mesh(0.05, 32, 64), 200, np.random.default_rng(1))
    assert np.abs(np.linalg.norm(points, axis=1) - 0.05).max() < 5e-4
    assert np.einsum("ij,ij->i", normals, points / np.linalg.norm(points, axis=1, keepdims=True)).min() > 0.99


def test_smooth_max_bounds_and_gradient():
    x = np.array([0.01, -0.02, 0.004])
    value, weights = smooth_max(x, 0.002)
    assert 0.01 <= value <= 0.01 + 0.002 * np.log(4)
    step = 1e-7
    fd = [
        (smooth_max(x + step * e, 0.002)[0] - smooth_max(x - step * e, 0.002)[0]) / (2 * step)
        for e in np.eye(3)
    ]
    np.testing.assert_allclose(weights, fd, atol=1e-6)
    assert smooth_max(np.array([-1.0, -2.0]), 0.002)[0] == pytest.approx(0.0, abs=1e-12)  # ReLU: 0 wins


def _sphere_points(directions):
    d = np.asarray(directions, float)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return 0.05 * d, d


def test_force_closure_known_cases():
    tetra = [[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]
    result = force_closure(*_sphere_points(tetra), mu=0.5)
    assert result.closure and 0 < result.epsilon < 1 and result.n_contacts == 4
    assert not force_closure(*_sphere_points([[1, 0, 0], [-1, 0, 0]]), mu=0.5).closure  # spins about the axis
    assert not force_closure(
        *_sphere_points([[0, 0, 1], [0.1, 0, 1], [0, 0.1, 1]]), mu=0.5
    ).closure  # one side
    assert not force_closure(*_sphere_points([[1, 0, 0]]), mu=0.5).closure
    frictionless = force_closure(*_sphere_points(tetra), mu=0.0)
    assert not frictionless.closure  # a sphere's normals all pass through its centre: no torque
    more = force_closure(*_sphere_points(tetra), mu=0.9)
    assert more.epsilon > result.epsilon


def test_antipodal_pairs():
    from rndf_grasp.closure import antipodal

    x = np.array([1.0, 0.0, 0.0])
    opposite = np.stack([x, -x]) * 0.03  # points on a sphere of 3 cm, normals outward
    assert antipodal(opposite, opposite / 0.03, mu=0.5)
    tilted = np.array([[0.03, 0.0, 0.0], [-0.03, 0.0, 0.02]])  # the line 18 degrees off the normals
    assert antipodal(tilted, np.stack([x, -x]), mu=0.5)
    assert not antipodal(tilted, np.stack([x, -x]), mu=0.2)  # beyond a 11 degree cone
    side = np.array([[0.03, 0.0, 0.0], [0.0, 0.03, 0.0]])
    assert not antipodal(side, side / 0.03, mu=0.5)
    assert not antipodal(opposite[:1], opposite[:1] / 0.03)  # one contact


def test_free_links_keep_half_the_object_points_spacing():
    """A free link near every one of a big object's points can still reach between them
    into the object: the planner keeps free links at least half the points' spacing away
    (at least the configured clearance)."""
    from rndf_grasp.hand import HAND_LINKS
    from rndf_grasp.planner import PlannerConfig, PlanningProblem
    from rndf_grasp.scene import scene_from_dict

    names = tuple(f"lbr_iiwa_link_{i}" for i in range(8)) + HAND_LINKS
    config = PlannerConfig()

    def clearance(radius: float) -> float:
        scene = scene_from_dict(
            {"object": {"shape": "sphere", "radius": radius, "position": [0.6, 0.0, radius + 0.001]}}
        )
        return PlanningProblem.build(scene, "wrap", names, config).free_clearance

    big = 0.1  # a 20 cm sphere: 300 points about 2 cm apart
    spacing = np.sqrt(4 * np.pi * big**2 / config.object_points)
    assert clearance(big) == pytest.approx(0.5 * spacing, rel=0.02)  # the mesh is a little smaller
    assert clearance(0.02) == config.free_clearance  # points 4 mm apart: the configured 5 mm


def test_a_restart_ends_the_search_with_two_digits_or_antipodal_tips():
    from types import SimpleNamespace

    from rndf_grasp.planner import PlannerConfig, good_enough

    power, pinch = (SimpleNamespace(problem=SimpleNamespace(grasp_type=t)) for t in ("power", "pinch"))
    assert good_enough(power, touching=2, quality=0) and not good_enough(power, touching=1, quality=2)
    assert good_enough(pinch, touching=0, quality=2) and not good_enough(pinch, touching=2, quality=1)
    assert PlannerConfig().restarts == 6  # a miss gets the next start, until every start is tried
