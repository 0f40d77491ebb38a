"""rndf_client.wire's check of points and obstacle points: one comparison where every value
is finite and near the base, the same messages as the separate checks otherwise."""

from __future__ import annotations

import numpy as np
import pytest

from rndf_client import wire
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb

M = 3
MODEL = wire.ModelSpec(
    n_joints=M, n_links=2, joint_names=("a", "b", "c"),
    lower=np.full(M, -3.0), upper=np.full(M, 3.0),
    trained_lower=np.full(M, -3.0), trained_upper=np.full(M, 3.0),
)


def distance_request(points: np.ndarray) -> pb.DistanceRequest:
    return pb.DistanceRequest(q=wire.encode(np.zeros((1, M), np.float32)), points=wire.encode(points),
                              point_mode=pb.POINT_MODE_CLOUD)


def collision_request(points: np.ndarray) -> pb.CheckCollisionRequest:
    return pb.CheckCollisionRequest(q=wire.encode(np.zeros((1, M), np.float32)),
                                    obstacle_points=wire.encode(points))


CASES = [
    (np.nan, r"element \[1, 2\] is nan; every value must be finite \(1 of 6 are not\)"),
    (np.inf, r"element \[1, 2\] is inf; every value must be finite"),
    (-np.inf, r"element \[1, 2\] is -inf; every value must be finite"),
    (2e6, r"element \[1, 2\] is 2e\+06 m; every coordinate must be within \+-1e\+06 m"),
    (-2e6, r"element \[1, 2\] is -2e\+06 m; every coordinate must be within"),
]


@pytest.mark.parametrize(("value", "match"), CASES)
def test_a_bad_point_is_refused_naming_it(value, match):
    points = np.zeros((2, 3), np.float32)
    points[1, 2] = value
    with pytest.raises(wire.RequestError, match="points: " + match):
        wire.check_distance(distance_request(points), MODEL, wire.Limits())
    with pytest.raises(wire.RequestError, match="obstacle_points: " + match):
        wire.check_collision(collision_request(points), MODEL, wire.Limits())


def test_a_non_finite_value_is_named_before_a_far_one():
    points = np.zeros((2, 3), np.float32)
    points[0, 0], points[1, 1] = 5e6, np.nan
    with pytest.raises(wire.RequestError, match=r"points: element \[1, 1\] is nan"):
        wire.check_distance(distance_request(points), MODEL, wire.Limits())


def test_points_at_the_bound_pass():
    points = np.array([[1e6, -1e6, 0.0], [0.5, 0.0, -0.25]], np.float32)
    inputs = wire.check_distance(distance_request(points), MODEL, wire.Limits())
    np.testing.assert_array_equal(inputs.points, points)
    inputs = wire.check_collision(collision_request(points), MODEL, wire.Limits())
    np.testing.assert_array_equal(inputs.obstacles, points)
