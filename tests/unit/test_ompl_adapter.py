"""rndf_client.ompl: plain bools, edges in OMPL's order with early exit, failures as invalid."""

from __future__ import annotations

import logging

import numpy as np
import pytest

ob = pytest.importorskip("ompl.base")

from rndf_client import Unavailable  # noqa: E402
from rndf_client._gen.rndf.v1 import scene_pb2  # noqa: E402
from rndf_client.ompl import bisection_order, use_scene  # noqa: E402
from rndf_client.scenes import Scene  # noqa: E402
from rndf_client.wire import decode, encode  # noqa: E402


class Client:
    """Answers CheckCollision as a server would for 'a configuration collides when its first
    joint exceeds 0.5', with early exit; records every request."""

    model_id = "arm"

    def __init__(self, fail: bool = False) -> None:
        self.requests, self.fail = [], fail

    def _call(self, method, request, timeout):
        from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb

        assert method == "CheckCollision"
        self.requests.append(request)
        if self.fail:
            raise Unavailable("UNAVAILABLE: the server went away")
        q = decode(request.q)
        collided = q[:, 0] > 0.5
        hits = np.flatnonzero(collided)
        checked = int(hits[0]) + 1 if hits.size and request.stop_at_first_collision else len(q)
        collided[checked:] = False
        n = len(q)
        return pb.CheckCollisionResponse(
            collided=encode(collided), min_distance=encode(np.where(collided, -0.01, 0.1).astype(np.float32)),
            closest_link=encode(np.zeros(n, np.int32)), closest_point=encode(np.zeros(n, np.int32)),
            first_collision=int(hits[0]) if hits.size else -1, num_checked=checked)


def _setup(client):
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(-1.0)
    bounds.setHigh(1.0)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    scene = Scene(client, scene_pb2.SceneInfo(scene_id="s", model_id="arm", num_points=3))
    checker, motions = use_scene(si, scene, safety_margin=0.02)
    si.setup()
    return space, si, checker, motions


def _state(space, *values):
    state = space.allocState()
    for i, v in enumerate(values):
        state[i] = v
    return state


def test_bisection_order_is_ompls():
    assert bisection_order(1) == [1]
    assert bisection_order(7) == [7, 3, 1, 5, 2, 4, 6]  # breadth first, as DiscreteMotionValidator
    assert sorted(bisection_order(20)) == list(range(1, 21))


def test_states_and_edges_are_plain_bools_in_ompls_order():
    client = Client()
    space, _si, checker, motions = _setup(client)
    free, hit = checker.isValid(_state(space, 0.0, 0.0)), checker.isValid(_state(space, 0.9, 0.0))
    assert free is True and hit is False
    assert client.requests[-1].safety_margin == pytest.approx(0.02)
    a, b = _state(space, -0.5, 0.0), _state(space, 0.9, 0.0)
    valid = motions.checkMotion(a, b)
    assert valid is False and type(valid) is bool
    request = client.requests[-1]
    assert request.stop_at_first_collision and request.scene_id == "s"
    q = decode(request.q)
    n = int(space.validSegmentCount(a, b))
    assert len(q) == n
    np.testing.assert_allclose(q[0], [0.9, 0.0], atol=1e-6)  # the end state first, as OMPL checks
    steps = np.array(bisection_order(n))
    np.testing.assert_allclose(q[:, 0], -0.5 + steps / n * 1.4, atol=1e-6)
    assert motions.checkMotion(a, _state(space, 0.4, 0.2)) is True
    assert motions.stats.calls == 2 and checker.stats.calls == 2


def test_service_errors_make_states_invalid_and_warn(caplog):
    space, _si, checker, motions = _setup(Client(fail=True))
    with caplog.at_level(logging.WARNING, logger="rndf_client.ompl"):
        assert checker.isValid(_state(space, 0.0, 0.0)) is False
        assert motions.checkMotion(_state(space, 0.0, 0.0), _state(space, 0.1, 0.0)) is False
    assert checker.stats.failures == 1 and motions.stats.failures == 1
    assert "UNAVAILABLE" in caplog.text and "invalid" in caplog.text


def test_a_planner_solves_through_the_adapter():
    from ompl import geometric as og

    client = Client()
    space, si, _checker, _motions = _setup(client)
    ss = og.SimpleSetup(si)
    ss.setStartAndGoalStates(_state(space, -0.9, -0.9), _state(space, 0.4, 0.9))
    ss.setPlanner(og.RRTConnect(si))
    assert ss.solve(5.0) and ss.haveExactSolutionPath()
    ss.simplifySolution()
    path = ss.getSolutionPath()
    assert all(path.getState(i)[0] <= 0.5 for i in range(path.getStateCount()))


def test_answers_are_kept_per_scene_revision():
    client = Client()
    space, _si, checker, motions = _setup(client)
    state, a, b = _state(space, 0.1, 0.0), _state(space, -0.5, 0.0), _state(space, 0.2, 0.0)
    assert checker.isValid(state) is True and checker.isValid(state) is True
    assert motions.checkMotion(a, b) is True and motions.checkMotion(a, b) is True
    assert len(client.requests) == 2 and checker.stats.cache_hits == 1 and motions.stats.cache_hits == 1
    checker.scene._info.revision = 2  # an update: asked again
    assert checker.isValid(state) is True and len(client.requests) == 3
    failing = Client(fail=True)
    checker.scene._client = failing
    checker.scene._info.revision = 3
    assert checker.isValid(state) is False and checker.isValid(state) is False
    assert len(failing.requests) == 2  # a failure is not kept


def test_the_fake_server_serves_scenes():
    from rndf_client import DistanceClient, NotFound
    from rndf_client.testing import FakeRndfServer

    with FakeRndfServer() as server, DistanceClient(server.address, timeout=10) as client:
        points = np.random.default_rng(0).uniform(-1, 1, (40, 3)).astype(np.float32)
        scene = Scene.register(client, points)
        q = np.random.default_rng(1).uniform(-1, 1, (12, 3)).astype(np.float32)
        plain = client.check_collision(q, points, safety_margin=0.3)
        on_scene = scene.check_collision(q, safety_margin=0.3)
        np.testing.assert_array_equal(on_scene.collided, plain.collided)
        np.testing.assert_array_equal(on_scene.min_distance, plain.min_distance)
        edge = scene.check_collision(q, safety_margin=0.3, stop_at_first_collision=True)
        hits = np.flatnonzero(plain.collided)
        assert edge.first_collision == (int(hits[0]) if hits.size else -1)
        assert edge.num_checked == (int(hits[0]) + 1 if hits.size else len(q))
        assert scene.update(points[:5], replace=True).num_points == 5 and scene.revision == 2
        scene.delete()
        with pytest.raises(NotFound):
            scene.check_collision(q)
