"""Culling by link bounding spheres against the unculled path, on the bundled K=64 model with
its recorded bounds: the same collided flags (per configuration and per link) on random
scenes, the same minimum wherever it is below the margin, and a lower bound elsewhere."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rndf.bounds import LinkBounds, bounds_from_robot, default_slack
from rndf.bundled import bundled_model_dir
from rndf.checkpoint import load_checkpoint
from rndf_server.chain_poses import ChainPoses
from rndf_server.compute import CollisionWork, Evaluator, run
from rndf_server.culling import culler_for
from rndf_server.registry import ServedModel
from rndf_server.scenes import SceneStore


@pytest.fixture(scope="module")
def served():
    path = bundled_model_dir() / "iiwa-rndf-k64.safetensors"
    checkpoint = load_checkpoint(path)
    if checkpoint.link_bounds is None:
        pytest.fail(f"{path} records no link_bounds (scripts/record_link_bounds.py)")
    model = ServedModel.from_checkpoint(checkpoint, torch.device("cpu"))
    return model, Evaluator(checkpoint.network, domain=checkpoint.domain)


def test_chain_poses_match_the_robots_fk(iiwa):
    poses = ChainPoses(iiwa.urdf_text, iiwa.joint_names, iiwa.link_names)
    q = iiwa.sample_q(32, np.random.default_rng(0))
    np.testing.assert_allclose(poses(q), iiwa.forward_kinematics(q).numpy(), atol=1e-6, rtol=0)


def test_spheres_hold_every_vertex_and_the_hull(iiwa):
    bounds = bounds_from_robot(iiwa, 0.05)
    rng = np.random.default_rng(0)
    for name, mesh in zip(iiwa.link_names, iiwa.meshes, strict=True):
        spheres = bounds.links[name]
        assert (spheres.distance(mesh.vertices) <= 0).all(), name
        # points of the convex hull: random convex combinations of vertices
        weights = rng.dirichlet(np.ones(4), size=2000)
        picks = rng.integers(0, len(mesh.vertices), (2000, 4))
        inside = np.einsum("nk,nkj->nj", weights, mesh.vertices[picks])
        assert (spheres.distance(inside) <= 0).all(), name
    assert LinkBounds.from_dict(bounds.to_dict()).to_dict() == bounds.to_dict()


def test_sphere_distance_is_a_lower_bound_of_the_mesh_distance(iiwa):
    import trimesh

    bounds = bounds_from_robot(iiwa, 0.05)
    rng = np.random.default_rng(1)
    for name, mesh in zip(iiwa.link_names, iiwa.meshes, strict=True):
        points = rng.uniform(-0.6, 0.6, (400, 3))
        exact = trimesh.proximity.ProximityQuery(mesh.to_trimesh()).on_surface(points)[1]
        outside = bounds.links[name].distance(points) > 0
        assert (bounds.links[name].distance(points)[outside] <= exact[outside] + 1e-9).all(), name


def test_default_slack():
    assert default_slack({"max_abs_error_m": 0.05}) == pytest.approx(0.075)
    assert default_slack({"max_abs_error_m": 0.001}) == 0.02
    assert default_slack({}) == 0.06


@pytest.mark.parametrize("path", ["compiled", "numpy"])
@pytest.mark.parametrize("n_points", [60, 400])
def test_culled_answers_equal_the_unculled_ones(served, n_points, path, monkeypatch):
    model, evaluator = served
    culler = culler_for(model)
    assert culler is not None and culler.slack_m >= default_slack(model.evaluation)
    if path == "numpy":  # the fallback (no C compiler, RNDF_NATIVE_CULL=0): the KD-tree
        monkeypatch.setattr(culler, "native", None)
    elif culler.native is None:
        pytest.skip("no C compiler: the compiled culling is unavailable")
    store, rng = SceneStore(), np.random.default_rng(n_points)
    collided, answers = 0, 0
    for _ in range(3):
        points = rng.uniform([-1.0, -1.0, -0.3], [1.0, 1.0, 1.4], (n_points, 3)).astype(np.float32)
        points = points[np.linalg.norm(points - [0.0, 0.0, 0.1], axis=1) > 0.35]  # off the fixed base
        scene = store.register("", model.id, points, 60)
        q = torch.from_numpy(rng.uniform(model.lower, model.upper, (48, 7)).astype(np.float32))
        for margin in (0.0, 0.02, 0.1):
            unculled = run(CollisionWork(q, torch.from_numpy(points), safety_margin=margin, n_links=8,
                                         link_collided=True), evaluator)
            work = culler.collision_work(q, scene, margin, 8, link_collided=True, max_samples=2**22)
            culled = run(work, evaluator, max_samples=700)  # several passes, split configurations
            assert work.n_samples < 48 * len(points)
            np.testing.assert_array_equal(culled.collided, unculled.collided)
            np.testing.assert_array_equal(culled.link_collided, unculled.link_collided)
            below = unculled.min_distance < margin
            np.testing.assert_allclose(culled.min_distance[below], unculled.min_distance[below], atol=1e-6)
            np.testing.assert_array_equal(culled.closest_point[below], unculled.closest_point[below])
            np.testing.assert_array_equal(culled.closest_link[below], unculled.closest_link[below])
            assert (culled.min_distance[~below] >= margin).all()
            assert (culled.min_distance[~below] <= unculled.min_distance[~below] + 1e-6).all()
            collided, answers = collided + int(below.sum()), answers + below.size
    assert 0 < collided < answers  # the scenes are neither empty nor full


def test_no_candidates_reports_the_exact_sphere_distance(served):
    model, evaluator = served
    culler = culler_for(model)
    points = np.array([[3.0, 0.0, 0.5], [0.0, -4.0, 0.2]], np.float32)
    scene = SceneStore().register("", model.id, points, 60)
    q = torch.zeros(2, 7)
    result = run(culler.collision_work(q, scene, 0.02, 8, link_collided=False, max_samples=100), evaluator)
    centers = culler.world_spheres(q.numpy().astype(np.float64))[0]
    gaps = np.linalg.norm(points[:, None] - centers[None], axis=2) - culler.radii[None]
    np.testing.assert_allclose(result.min_distance, gaps.min(), rtol=1e-6)
    assert not result.collided.any()
    assert result.closest_point[0] == np.unravel_index(gaps.argmin(), gaps.shape)[0]


def test_models_without_bounds_are_not_culled(tmp_path):
    from rndf_server.testing import make_checkpoint

    checkpoint = load_checkpoint(make_checkpoint(tmp_path / "m.safetensors", model_id="m"))
    assert checkpoint.link_bounds is None
    assert culler_for(ServedModel.from_checkpoint(checkpoint, torch.device("cpu"))) is None


def _scene_points(rng: np.random.Generator, kind: str) -> np.ndarray:
    if kind == "near":  # around the arm, some inside its reach
        return rng.uniform([-1.0, -1.0, -0.3], [1.0, 1.0, 1.4], (500, 3))
    if kind == "far and near":  # a wide box: coarser cells than the base size
        near = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.2], (300, 3))
        angle = rng.uniform(0, 2 * np.pi, 3000)
        far = np.stack([6 * np.cos(angle), 6 * np.sin(angle), rng.uniform(0, 3, 3000)], axis=1)
        return np.concatenate([near, far])
    if kind == "one point":
        return np.array([[0.4, 0.1, 0.7]])
    if kind == "duplicates":  # the same points twice, and a flat patch (a zero extent)
        patch = np.stack([rng.uniform(0.2, 0.6, 200), rng.uniform(-0.3, 0.3, 200), np.full(200, 0.5)], axis=1)
        return np.concatenate([patch, patch])
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["near", "far and near", "one point", "duplicates"])
def test_compiled_culling_equals_the_numpy_path(served, kind):
    from scipy.spatial import cKDTree

    from rndf import scene_cull

    model, _ = served
    culler = culler_for(model)
    if culler.native is None:
        pytest.skip("no C compiler: the compiled culling is unavailable")
    rng = np.random.default_rng(7)
    points = _scene_points(rng, kind).astype(np.float32)
    grid = scene_cull.SceneGrid(points)
    assert np.prod(grid.dims) <= scene_cull.MAX_CELLS
    tree = cKDTree(points.astype(np.float64))
    q = rng.uniform(model.lower, model.upper, (40, 7))
    for threshold in (0.0, 0.05, 0.2):
        want = culler.candidates(q, tree, len(points), threshold)
        got = culler.grid_candidates(q, grid, threshold, 2**22)
        np.testing.assert_array_equal(got.starts, want.starts)
        np.testing.assert_array_equal(got.config_index, want.config_index)
        np.testing.assert_array_equal(got.point_index, want.point_index)
        np.testing.assert_allclose(got.bound, want.bound, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(got.bound_link, want.bound_link)
        # the point attaining the bound: the same, or one exactly as near (duplicates)
        same = got.bound_point == want.bound_point
        if not same.all():
            assert kind == "duplicates"
            np.testing.assert_array_equal(points[got.bound_point[~same]], points[want.bound_point[~same]])


def test_compiled_culling_refuses_more_pairs_than_allowed(served):
    from rndf import scene_cull
    from rndf_server.errors import ResourceExhausted

    model, _ = served
    culler = culler_for(model)
    if culler.native is None:
        pytest.skip("no C compiler: the compiled culling is unavailable")
    points = np.random.default_rng(0).uniform(-0.5, 0.5, (2000, 3)).astype(np.float32) + [0.0, 0.0, 0.6]
    grid = scene_cull.SceneGrid(points)
    q = np.zeros((64, 7))
    everything = culler.grid_candidates(q, grid, 1.0, 2**22)  # over the first capacity: grown
    assert everything.point_index.size == 64 * 2000
    with pytest.raises(ResourceExhausted, match="limit of 1000 per request"):
        culler.grid_candidates(q, grid, 1.0, 1000)
    # a fresh chain (its first buffer 1,024 pairs): exactly the limit passes, one less does not,
    # and no buffer beyond the limit is asked for on the way
    chain = scene_cull.SphereChain(culler.poses.program(), culler.sphere_link, culler.centers, culler.radii)
    assert chain.cull(grid, q[:1], 1.0, 2000).point.size == 2000
    chain = scene_cull.SphereChain(culler.poses.program(), culler.sphere_link, culler.centers, culler.radii)
    with pytest.raises(scene_cull.TooManyCandidates) as refused:
        chain.cull(grid, q[:1], 1.0, 1999)
    assert refused.value.at_least >= 2000


def test_compiled_culling_equals_the_numpy_path_on_random_scenes(served):
    """Random scenes of every scale (a few centimetres to tens of metres: coarse cells),
    flat ones, duplicated points, configurations a little beyond the limits, any threshold."""
    from scipy.spatial import cKDTree

    from rndf import scene_cull

    model, _ = served
    culler = culler_for(model)
    if culler.native is None:
        pytest.skip("no C compiler: the compiled culling is unavailable")
    rng = np.random.default_rng(123)
    for _ in range(12):
        n = int(rng.integers(1, 2000))
        points = rng.uniform(-1, 1, 3) * rng.choice([0.0, 0.5, 2.0]) + rng.normal(size=(n, 3)) * rng.choice(
            [0.05, 0.3, 1.0, 20.0])
        if rng.random() < 0.3:
            points[:, rng.integers(3)] = rng.uniform(-1, 1)
        if rng.random() < 0.3:
            points = np.concatenate([points, points[: n // 2]])
        points = points.astype(np.float32)
        q = rng.uniform(model.lower * 1.1, model.upper * 1.1, (int(rng.integers(1, 100)), 7))
        threshold = float(rng.choice([0.0, 0.01, 0.1, 0.5]))
        want = culler.candidates(q, cKDTree(points.astype(np.float64)), len(points), threshold)
        got = culler.grid_candidates(q, scene_cull.SceneGrid(points), threshold, 2**26)
        np.testing.assert_array_equal(got.starts, want.starts)
        np.testing.assert_array_equal(got.point_index, want.point_index)
        np.testing.assert_allclose(got.bound, want.bound, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(got.bound_link, want.bound_link)
        np.testing.assert_array_equal(points[got.bound_point], points[want.bound_point])
