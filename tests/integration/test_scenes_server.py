"""Planning scenes on a real server with the bundled K=64 model (its link bounds recorded):
CheckCollision on a scene (culled) answers as on the same points sent with the call
(unculled), early exit, Distance and streams on a scene, tokens, limits and bad input."""

from __future__ import annotations

import shutil

import grpc
import numpy as np
import pytest

from rndf.bundled import bundled_model_dir
from rndf_client import DistanceClient, InvalidArgument, NotFound, ResourceExhausted
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc, scene_pb2
from rndf_client.scenes import Scene, box, sphere
from rndf_client.wire import decode, encode
from rndf_server.app import run_server
from rndf_server.config import ServerConfig

MODEL = "iiwa-rndf-k64"
TOKENS = ("alice", "bob")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    directory = tmp_path_factory.mktemp("scene-models")
    shutil.copy(bundled_model_dir() / f"{MODEL}.safetensors", directory)
    config = ServerConfig(address="127.0.0.1:0", model_dir=directory, torch_threads=1, auth_tokens=TOKENS,
                          max_scenes=4, max_scene_points=5000)
    with run_server(config) as running:
        yield running


@pytest.fixture
def client(server):
    with DistanceClient(server.address, token="alice", timeout=60) as c:
        yield c


def _scene_points(rng, n):
    points = rng.uniform([-0.9, -0.9, -0.2], [0.9, 0.9, 1.3], (n, 3)).astype(np.float32)
    return points[np.linalg.norm(points - [0.0, 0.0, 0.1], axis=1) > 0.35]


def _q(client, rng, n):
    model = client.get_model()
    lower = np.array([j.lower for j in model.joints])
    upper = np.array([j.upper for j in model.joints])
    return rng.uniform(lower, upper, (n, len(lower))).astype(np.float32)


def test_the_culler_is_built_with_the_model_and_scenes_get_a_grid(server, client):
    from rndf import scene_cull
    from rndf_server import culling

    model = server.registry.resolve(MODEL)
    with culling._lock:  # built while the model loaded, not by the first scene call
        assert model in culling._cullers
    with Scene.register(client, _scene_points(np.random.default_rng(5), 200)) as scene:
        stored = server.servicer.scenes.get(_owner_of_alice(), scene.scene_id)
        assert (stored.grid is not None) == scene_cull.available()
        if stored.grid is not None:
            assert stored.grid.n_points == scene.num_points


def _owner_of_alice() -> str:
    from rndf_server.scenes import owner_of

    return owner_of([("authorization", "Bearer alice")])


def test_scene_answers_as_the_same_points_sent_with_the_call(client):
    rng = np.random.default_rng(0)
    points = _scene_points(rng, 300)
    q = _q(client, rng, 40)
    with Scene.register(client, points) as scene:
        assert scene.culled and scene.num_points == len(points) and scene.model_id == MODEL
        for margin in (0.0, 0.03):
            culled = scene.check_collision(q, safety_margin=margin, link_collided=True)
            plain = client.check_collision(q, points, safety_margin=margin, link_collided=True)
            np.testing.assert_array_equal(culled.collided, plain.collided)
            np.testing.assert_array_equal(culled.link_collided, plain.link_collided)
            below = plain.min_distance < margin
            assert 0 < below.sum() < len(q)
            np.testing.assert_allclose(culled.min_distance[below], plain.min_distance[below], atol=1e-6)
            np.testing.assert_array_equal(culled.closest_point[below], plain.closest_point[below])
            assert culled.first_collision == int(np.flatnonzero(plain.collided)[0])
            assert culled.num_checked == len(q)


def test_stop_at_first_collision(client):
    rng = np.random.default_rng(1)
    points = _scene_points(rng, 300)
    q = _q(client, rng, 40)
    plain = client.check_collision(q, points, safety_margin=0.02)
    hits = np.flatnonzero(plain.collided)
    free = q[~plain.collided]
    edge = np.concatenate([free[:7], q[hits[:2]], free[7:10]])  # the first collision at index 7
    with Scene.register(client, points) as scene:
        result = scene.check_collision(edge, safety_margin=0.02, stop_at_first_collision=True)
        assert result.first_collision == 7 and result.num_checked == 8
        assert not result.collided[:7].any() and result.collided[7] and not result.collided[8:].any()
        assert np.isnan(result.min_distance[8:]).all() and (result.closest_link[8:] == -1).all()
        np.testing.assert_allclose(result.min_distance[7], plain.min_distance[hits[0]], atol=1e-6)
        whole = scene.check_collision(free[:5], safety_margin=0.02, stop_at_first_collision=True)
        assert whole.first_collision == -1 and whole.num_checked == 5 and not whole.collided.any()
        # on a stream: the same answer
        stub = rndf_service_pb2_grpc.RndfServiceStub(client._channel)
        request = pb.StreamDistanceRequest(request_id="e", check_collision=scene.collision_request(
            edge, safety_margin=0.02, stop_at_first_collision=True))
        (answer,) = list(stub.StreamDistance(iter([request]), metadata=(("authorization", "Bearer alice"),)))
        assert answer.check_collision.first_collision == 7 and answer.check_collision.num_checked == 8
    # without a scene, on the call's own points
    stub = rndf_service_pb2_grpc.RndfServiceStub(client._channel)
    response = stub.CheckCollision(pb.CheckCollisionRequest(
        q=encode(edge), obstacle_points=encode(points), safety_margin=0.02, stop_at_first_collision=True),
        metadata=(("authorization", "Bearer alice"),))
    assert response.first_collision == 7 and response.num_checked == 8


def test_distance_on_a_scene_and_updates(client):
    rng = np.random.default_rng(2)
    points = _scene_points(rng, 50)
    q = _q(client, rng, 3)
    stub = rndf_service_pb2_grpc.RndfServiceStub(client._channel)
    auth = (("authorization", "Bearer alice"),)
    with Scene.register(client, points, primitives=[sphere((0.6, 0.0, 0.5), 0.1)]) as scene:
        assert scene.num_points > len(points)
        scene.update(points, replace=True)
        assert scene.num_points == len(points) and scene.revision == 2
        response = stub.Distance(pb.DistanceRequest(q=encode(q), scene_id=scene.scene_id,
                                                    point_mode=pb.POINT_MODE_CLOUD), metadata=auth)
        want = client.distance(q, points, mode="cloud").d
        np.testing.assert_allclose(decode(response.distance), want, atol=1e-6)
        scene.update(points[:5])
        assert scene.num_points == len(points) + 5 and scene.revision == 3


def test_scenes_are_per_token(server, client):
    with Scene.register(client, np.zeros((1, 3), np.float32) + 0.7) as scene:
        with DistanceClient(server.address, token="bob", timeout=30) as other:
            stranger = Scene(other, scene._info)
            with pytest.raises(NotFound, match="scene_id"):
                stranger.check_collision(np.zeros(7))
            with pytest.raises(NotFound):
                stranger.delete()
        assert not scene.check_collision(np.zeros(7), safety_margin=0.01).collided[0]


def _status(call):
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), info.value.details()


def test_bad_input_names_the_field(client):
    stub = rndf_service_pb2_grpc.RndfServiceStub(client._channel)
    auth = (("authorization", "Bearer alice"),)
    q = encode(np.zeros((1, 7), np.float32))
    with Scene.register(client, np.full((2, 3), 0.8, np.float32)) as scene:
        cases = [
            (lambda: stub.CheckCollision(pb.CheckCollisionRequest(q=q, scene_id="nope"), metadata=auth),
             grpc.StatusCode.NOT_FOUND, "scene_id"),
            (lambda: stub.CheckCollision(pb.CheckCollisionRequest(
                q=q, scene_id=scene.scene_id, obstacle_points=encode(np.zeros((1, 3), np.float32))),
                metadata=auth), grpc.StatusCode.INVALID_ARGUMENT, "obstacle_points"),
            (lambda: stub.CheckCollision(pb.CheckCollisionRequest(
                q=encode(np.zeros((1, 6), np.float32)), scene_id=scene.scene_id), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "q"),
            (lambda: stub.CheckCollision(pb.CheckCollisionRequest(
                q=q, scene_id=scene.scene_id, model_id="iiwa-rndf-k128"), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "model_id"),
            (lambda: stub.CheckCollision(pb.CheckCollisionRequest(
                q=q, scene_id=scene.scene_id, safety_margin=-1), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "safety_margin"),
            (lambda: stub.Distance(pb.DistanceRequest(q=q, scene_id=scene.scene_id,
                                                      point_mode=pb.POINT_MODE_PAIRED), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "point_mode"),
            (lambda: stub.UpdateScene(scene_pb2.UpdateSceneRequest(scene_id=scene.scene_id), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "mode"),
            (lambda: stub.RegisterScene(scene_pb2.RegisterSceneRequest(
                primitives=[sphere((0, 0, 0), 0)]), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "primitives[0].sphere.radius"),
            (lambda: stub.RegisterScene(scene_pb2.RegisterSceneRequest(
                points=encode(np.full((2, 3), np.nan, np.float32))), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "points"),
            (lambda: stub.RegisterScene(scene_pb2.RegisterSceneRequest(
                points=encode(np.zeros((2, 2), np.float32))), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "points"),
            (lambda: stub.RegisterScene(scene_pb2.RegisterSceneRequest(ttl_s=-3), metadata=auth),
             grpc.StatusCode.INVALID_ARGUMENT, "ttl_s"),
            (lambda: stub.RegisterScene(scene_pb2.RegisterSceneRequest(model_id="ghost"), metadata=auth),
             grpc.StatusCode.NOT_FOUND, "model_id"),
            (lambda: stub.RegisterScene(scene_pb2.RegisterSceneRequest(
                primitives=[box((0, 0, 0), (1, 1, 1))], primitive_spacing=0.002), metadata=auth),
             grpc.StatusCode.RESOURCE_EXHAUSTED, "points and primitives"),
            (lambda: stub.RegisterScene(scene_pb2.RegisterSceneRequest(
                points=encode(np.zeros((5001, 3), np.float32))), metadata=auth),
             grpc.StatusCode.RESOURCE_EXHAUSTED, "points"),
        ]
        for call, code, field in cases:
            got_code, details = _status(call)
            assert got_code == code and details.startswith(field), (code, field, details)


def test_scene_count_is_bounded(client):
    scenes = []
    try:
        with pytest.raises(ResourceExhausted, match="max-scenes 4"):
            for _ in range(5):
                scenes.append(Scene.register(client, np.full((1, 3), 0.9, np.float32)))
    finally:
        for scene in scenes:
            scene.delete()
    with Scene.register(client) as empty:  # checked before sending, as the client's other methods do
        with pytest.raises(ValueError, match="safety_margin"):
            empty.check_collision(np.zeros(7), safety_margin=float("nan"))
        with pytest.raises(InvalidArgument, match="q"):
            empty.check_collision(np.zeros(6))
        nothing = empty.check_collision(np.zeros((2, 7)), safety_margin=0.1)
        assert not nothing.collided.any() and np.isinf(nothing.min_distance).all()
