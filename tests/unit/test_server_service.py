"""The servicer without a network: status translation while starting and draining."""

from __future__ import annotations

import grpc
import pytest

import rndf_server
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_server.codec import Limits
from rndf_server.metrics import Metrics
from rndf_server.registry import ModelRegistry
from rndf_server.service import RndfServicer


class Aborted(Exception):
    pass


class FakeContext:
    def __init__(self) -> None:
        self.code = self.details = None

    def abort(self, code, details):
        self.code, self.details = code, details
        raise Aborted

    def time_remaining(self):
        return 10.0

    def add_callback(self, callback):
        return True

    def is_active(self):
        return True


def call(servicer, method, request):
    context = FakeContext()
    with pytest.raises(Aborted):
        result = getattr(servicer, method)(request, context)
        if method == "StreamDistance":
            list(result)
    return context


def test_compute_calls_are_unavailable_until_ready_and_while_draining():
    metrics = Metrics()
    servicer = RndfServicer(ModelRegistry({}), {}, Limits(), metrics)
    for method, request in (
        ("Distance", pb.DistanceRequest()),
        ("CheckCollision", pb.CheckCollisionRequest()),
        ("StreamDistance", iter([])),
    ):
        context = call(servicer, method, request)
        assert context.code == grpc.StatusCode.UNAVAILABLE and "starting" in context.details
    servicer.mark_ready()
    context = call(servicer, "Distance", pb.DistanceRequest())
    assert context.code == grpc.StatusCode.NOT_FOUND  # past the gate: no model loaded
    servicer.start_draining()
    context = call(servicer, "Distance", pb.DistanceRequest())
    assert context.code == grpc.StatusCode.UNAVAILABLE and "draining" in context.details
    # model listing stays available in every state
    assert servicer.ListModels(pb.ListModelsRequest(), FakeContext()).models == []
    counted = metrics.registry.get_sample_value(
        "rndf_requests_total", {"method": "Distance", "code": "UNAVAILABLE"}
    )
    assert counted == 2


def test_public_api_is_pinned():
    assert rndf_server.__all__ == ["RunningServer", "ServerConfig", "StartupError", "run_server"]


def test_accuracy_figures_the_evaluation_did_not_record_are_left_unset():
    from rndf_server.codec import _accuracy

    assert _accuracy({"mae_m": 0.001}) is None  # no RMSE: no Accuracy at all
    only_rmse = _accuracy({"rmse_m": 0.002, "mae_m": float("nan"), "max_abs_error": True})
    assert only_rmse.rmse == 0.002
    assert (only_rmse.mae, only_rmse.max_abs_error, only_rmse.num_samples) == (0.0, 0.0, 0)
    full = _accuracy({"rmse": 0.002, "mae": 0.001, "max_abs_error_m": 0.03, "num_samples": 5,
                      "dataset_manifest_sha256": "abc", "rmse_close_m": 0.0015, "seed_m": "x"})
    assert (full.mae, full.max_abs_error, full.num_samples, full.dataset) == (0.001, 0.03, 5, "abc")
    assert dict(full.extra) == {"rmse_close_m": 0.0015}  # numbers named in metres only
