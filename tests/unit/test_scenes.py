"""The scene store (lifetimes, limits, owners) and obstacle primitives as surface points."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from rndf_client.scenes import box, capsule, sphere
from rndf_server.errors import InvalidArgument, NotFound, ResourceExhausted
from rndf_server.primitives import PrimitiveError, surface_point_count, surface_points
from rndf_server.scenes import SceneLimits, SceneStore, owner_of


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _points(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, 3)).astype(np.float32)


def test_register_get_update_delete():
    store = SceneStore()
    scene = store.register("me", "arm", _points(10), 60)
    assert store.get("me", scene.scene_id) is scene and scene.revision == 1 and len(store) == 1
    added = store.update("me", scene.scene_id, _points(5, 1), replace=False, ttl_s=None)
    assert added.n_points == 15 and added.revision == 2
    np.testing.assert_array_equal(added.points[10:], _points(5, 1))
    assert added.tree.n == 15
    replaced = store.update("me", scene.scene_id, _points(3, 2), replace=True, ttl_s=None)
    assert replaced.n_points == 3 and replaced.revision == 3
    store.delete("me", scene.scene_id)
    with pytest.raises(NotFound, match="scene_id"):
        store.get("me", scene.scene_id)


def test_scenes_are_invisible_to_other_owners():
    store = SceneStore()
    scene = store.register(owner_of([("authorization", "Bearer a")]), "arm", _points(4), 60)
    with pytest.raises(NotFound):
        store.get(owner_of([("authorization", "Bearer b")]), scene.scene_id)
    with pytest.raises(NotFound):
        store.delete(owner_of(()), scene.scene_id)
    assert store.get(owner_of([("authorization", "Bearer a")]), scene.scene_id) is scene
    assert owner_of(None) == "" and owner_of([("x", "y")]) == ""


def test_scenes_expire_and_updates_renew_them():
    clock = Clock()
    store = SceneStore(clock=clock)
    scene = store.register("", "arm", _points(4), 10)
    clock.now += 9
    assert store.remaining_s(store.get("", scene.scene_id)) == pytest.approx(1)
    store.update("", scene.scene_id, _points(1), replace=False, ttl_s=None)  # renewed: 10 s again
    clock.now += 9
    store.get("", scene.scene_id)
    clock.now += 2
    with pytest.raises(NotFound, match="expired"):
        store.get("", scene.scene_id)
    assert len(store) == 0


def test_limits():
    store = SceneStore(SceneLimits(max_scenes=2, max_points=10))
    store.register("", "arm", _points(10), 60)
    with pytest.raises(ResourceExhausted, match="points"):
        store.register("", "arm", _points(11), 60)
    second = store.register("", "arm", _points(1), 60)
    with pytest.raises(ResourceExhausted, match="--max-scenes 2"):
        store.register("", "arm", _points(1), 60)
    with pytest.raises(ResourceExhausted, match="added"):
        store.update("", second.scene_id, _points(10), replace=False, ttl_s=None)
    store.delete("", second.scene_id)
    store.register("", "arm", _points(1), 60)  # room again
    assert store.ttl(0, "ttl_s") == SceneLimits().default_ttl_s
    for bad in (-1.0, float("nan"), 1e9):
        with pytest.raises(InvalidArgument, match="ttl_s"):
            store.ttl(bad, "ttl_s")


@pytest.mark.parametrize("primitive, distance", [
    (sphere((0.1, 0.2, 0.3), 0.15), lambda p: np.linalg.norm(p - [0.1, 0.2, 0.3], axis=1) - 0.15),
    (box((0.5, 0.0, 0.2), (0.1, 0.2, 0.05)),
     lambda p: np.abs(p - [0.5, 0.0, 0.2]) - [0.1, 0.2, 0.05]),
    (capsule((0.0, 0.0, 0.0), (0.0, 0.0, 0.4), 0.05),
     lambda p: np.linalg.norm(p - np.clip(p[:, 2:3], 0, 0.4) * [0, 0, 1], axis=1) - 0.05),
])
def test_primitive_surface_points(primitive, distance):
    spacing = 0.02
    points = surface_points(primitive, spacing)
    assert points.shape == (surface_point_count(primitive, spacing), 3) and points.dtype == np.float32
    d = distance(points.astype(np.float64))
    if d.ndim == 2:  # a box: on the surface means the largest face gap is 0
        d = d.max(axis=1)
    np.testing.assert_allclose(d, 0, atol=1e-6)
    # spread over the surface: every point has a neighbour within about the spacing
    from scipy.spatial import cKDTree

    gaps, _ = cKDTree(points).query(points, k=2)
    assert gaps[:, 1].max() < 2.5 * spacing


def test_rotated_box_and_bad_primitives():
    half = np.sqrt(0.5)
    points = surface_points(box((0, 0, 0), (0.2, 0.1, 0.1), (half, 0, 0, half)), 0.05)  # 90 deg about z
    assert np.abs(points[:, 1]).max() == pytest.approx(0.2, abs=1e-6)
    assert np.abs(points[:, 0]).max() == pytest.approx(0.1, abs=1e-6)
    with pytest.raises(PrimitiveError, match=r"sphere\.radius"):
        surface_point_count(sphere((0, 0, 0), -1), 0.02)
    with pytest.raises(PrimitiveError, match=r"box\.half_extents\.y"):
        surface_point_count(box((0, 0, 0), (0.1, 0, 0.1)), 0.02)
    with pytest.raises(PrimitiveError, match=r"sphere\.center"):
        surface_points(sphere((0, float("inf"), 0), 0.1), 0.02)
    from rndf_client._gen.rndf.v1 import scene_pb2

    with pytest.raises(PrimitiveError, match="shape"):
        surface_point_count(scene_pb2.Primitive(), 0.02)


def test_early_exit_chunks_grow_by_samples():
    from rndf_server.scene_service import chunks

    assert chunks(np.array([300, 0, 0, 10, 600, 5, 5])) == [(0, 1), (1, 5), (5, 7)]
    assert chunks(np.zeros(5, np.int64)) == [(0, 5)]
    assert chunks(np.full(8, 1000)) == [(0, 1), (1, 2), (2, 4), (4, 7), (7, 8)]  # >= 256, 512, 1024, ..
    spans = chunks(np.random.default_rng(0).integers(0, 50, 100))
    assert spans[0][0] == 0 and spans[-1][1] == 100
    assert all(a[1] == b[0] for a, b in itertools.pairwise(spans))
