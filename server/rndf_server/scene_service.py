"""The scene methods of rndf.v1.RndfService, and CheckCollision / Distance on a scene.

Nothing here knows about gRPC contexts: the servicer passes the caller's owner key
(``scenes.owner_of``) and a ``compute(work)`` that runs a work item on the model's batcher
and waits for it. Errors are ``ServiceError``s naming the field.

CheckCollision on a scene builds one work for its configurations: a
``culling.CulledCollisionWork`` over the (configuration, point) pairs that the model's link
bounding volumes cannot rule out, or, for a model without recorded volumes, the plain
``compute.CollisionWork`` over every point. With ``stop_at_first_collision`` the unary
method evaluates the configurations in order, in chunks of growing samples (256, 512,
...; configurations whose points are all culled cost none) and stops after the chunk
holding the first collision; on a stream the query is one work whose result is cut
after the first collision (the same answer; a stream's reader cannot wait between chunks).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rndf_client import wire
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import scene_pb2
from rndf_server import culling
from rndf_server.compute import CollisionResult, CollisionWork, DistanceWork
from rndf_server.errors import InvalidArgument, NotFound, ResourceExhausted
from rndf_server.primitives import PrimitiveError, surface_point_count, surface_points
from rndf_server.registry import ModelRegistry, ServedModel
from rndf_server.scenes import Scene, SceneStore

__all__ = [
    "SceneCollisionQuery",
    "check_collision",
    "decode_scene_collision",
    "decode_scene_distance",
    "delete_scene",
    "register_scene",
    "update_scene",
]

DEFAULT_SPACING_M = 0.02
# samples of an early-exit call's first pass; each next pass takes twice as many. A pass of a
# few hundred samples costs about what the pass itself costs to start
FIRST_CHUNK_SAMPLES = 256
MIN_SPACING_M = 0.002

Compute = Callable[[Any], Any]  # work -> its result (runs it on the model's batcher)


# ---------------------------------------------------------------------------------------
# Registering and updating


def _spacing(value: float, name: str) -> float:
    if value == 0:
        return DEFAULT_SPACING_M
    if not math.isfinite(value) or value < MIN_SPACING_M:
        raise InvalidArgument(f"{name}: must be 0 (the default, {DEFAULT_SPACING_M} m) or at least "
                              f"{MIN_SPACING_M} m, got {value}")
    return float(value)


def _scene_points(request: Any, store: SceneStore) -> np.ndarray:
    """The points of a Register/UpdateSceneRequest: its points then each primitive's surface
    points, (N, 3) float32. Checks the count against the limit before making any."""
    if request.HasField("points"):
        try:
            points = wire.decode(request.points, expected_shape=("N", 3), name="points", copy=True)
        except wire.ArrayDecodeError as exc:
            raise InvalidArgument(str(exc)) from None
        if not np.isfinite(points).all():
            raise InvalidArgument("points: every value must be finite")
        if (np.abs(points) > wire.MAX_COORDINATE_M).any():
            raise InvalidArgument(f"points: every coordinate must be within +-{wire.MAX_COORDINATE_M:.0e} m")
    else:
        points = np.zeros((0, 3), np.float32)
    spacing = _spacing(request.primitive_spacing, "primitive_spacing")
    total = points.shape[0]
    for i, primitive in enumerate(request.primitives):
        try:
            total += surface_point_count(primitive, spacing)
        except PrimitiveError as exc:
            raise InvalidArgument(f"primitives[{i}].{exc}") from None
        store.check_points(total, f"points and primitives (at primitive_spacing {spacing} m)")
    parts = [points]
    for i, primitive in enumerate(request.primitives):
        try:
            parts.append(surface_points(primitive, spacing))
        except PrimitiveError as exc:
            raise InvalidArgument(f"primitives[{i}].{exc}") from None
    return np.ascontiguousarray(np.concatenate(parts), dtype=np.float32)


def scene_info(scene: Scene, store: SceneStore, registry: ModelRegistry) -> scene_pb2.SceneInfo:
    model = registry.get(scene.model_id)
    return scene_pb2.SceneInfo(
        scene_id=scene.scene_id,
        model_id=scene.model_id,
        num_points=scene.n_points,
        ttl_s=store.remaining_s(scene),
        revision=scene.revision,
        culled=model is not None and culling.culler_for(model) is not None,
    )


def register_scene(request: scene_pb2.RegisterSceneRequest, registry: ModelRegistry, store: SceneStore,
                   owner: str) -> scene_pb2.RegisterSceneResponse:
    model = registry.resolve(request.model_id)
    ttl = store.ttl(request.ttl_s, "ttl_s")
    scene = store.register(owner, model.id, _scene_points(request, store), ttl)
    return scene_pb2.RegisterSceneResponse(scene=scene_info(scene, store, registry))


def update_scene(request: scene_pb2.UpdateSceneRequest, registry: ModelRegistry, store: SceneStore,
                 owner: str) -> scene_pb2.UpdateSceneResponse:
    modes = (scene_pb2.SCENE_UPDATE_MODE_ADD, scene_pb2.SCENE_UPDATE_MODE_REPLACE)
    if request.mode not in modes:
        raise InvalidArgument(
            f"mode: {'required' if request.mode == 0 else f'unknown value {request.mode}'}; set "
            "SCENE_UPDATE_MODE_ADD or SCENE_UPDATE_MODE_REPLACE")
    store.get(owner, request.scene_id)  # NOT_FOUND before any work on the points
    ttl = None if request.ttl_s == 0 else store.ttl(request.ttl_s, "ttl_s")
    points = _scene_points(request, store)
    scene = store.update(owner, request.scene_id, points,
                         replace=request.mode == scene_pb2.SCENE_UPDATE_MODE_REPLACE, ttl_s=ttl)
    return scene_pb2.UpdateSceneResponse(scene=scene_info(scene, store, registry))


def delete_scene(
    request: scene_pb2.DeleteSceneRequest, store: SceneStore, owner: str
) -> scene_pb2.DeleteSceneResponse:
    store.delete(owner, request.scene_id)
    return scene_pb2.DeleteSceneResponse()


# ---------------------------------------------------------------------------------------
# Queries on a scene


def _scene_model(scene: Scene, model_id: str, registry: ModelRegistry, prefix: str) -> ServedModel:
    if model_id and model_id != scene.model_id:
        raise InvalidArgument(f"{prefix}model_id: {model_id!r}, but scene {scene.scene_id!r} is for "
                              f"model {scene.model_id!r}; leave model_id empty or use that model")
    try:
        return registry.resolve(scene.model_id)
    except NotFound:
        raise NotFound(f"{prefix}scene_id: the scene's model {scene.model_id!r} is not served now") from None


def _service_error(exc: wire.RequestError) -> Exception:
    exhausted = exc.code == "RESOURCE_EXHAUSTED"
    return ResourceExhausted(exc.message) if exhausted else InvalidArgument(exc.message)


def _has_points(tensor: Any) -> bool:
    return any(s != 0 for s in tensor.shape) or bool(tensor.data)


_EMPTY_POINTS = wire.encode(np.zeros((0, 3), np.float32))  # copied from (CopyFrom), never changed


def _empty_points() -> Any:
    return _EMPTY_POINTS


class _StopAtFirst:
    """A collision work whose result is cut after the first configuration that collides
    (the stream's stop_at_first_collision: evaluated whole, answered as the unary method)."""

    def __init__(self, work: Any) -> None:
        self.work, self.n_samples, self.kind = work, work.n_samples, work.kind

    def inputs(self, start: int, stop: int) -> Any:
        return self.work.inputs(start, stop)

    def accept(self, start: int, stop: int, out: Any) -> None:
        self.work.accept(start, stop, out)

    def result(self) -> CollisionResult:
        return cut_after_first(self.work.result())


def cut_after_first(result: CollisionResult) -> CollisionResult:
    """``result`` with the configurations after the first collision marked not evaluated."""
    hits = np.flatnonzero(result.collided)
    if not hits.size or hits[0] == result.collided.shape[0] - 1:
        return result
    checked = int(hits[0]) + 1
    return merge([result], result.collided.shape[0], checked, [(0, checked)])


@dataclass(frozen=True)
class SceneCollisionQuery:
    """A CheckCollision on a scene: q (B, m) float32 on the model's device."""

    model: ServedModel
    scene: Scene
    q: torch.Tensor
    safety_margin: float
    link_collided: bool
    stop_at_first: bool
    q_clamped: bool
    max_samples: int
    # culling's (configuration, point) pairs for every configuration; None: not culled
    candidates: culling.Candidates | None = None

    def samples_per_config(self) -> np.ndarray:
        """(B,) the samples each configuration's evaluation takes."""
        if self.candidates is not None:
            return np.diff(self.candidates.starts)
        return np.full(self.q.shape[0], self.scene.n_points)

    def work_for(self, start: int, stop: int) -> Any:
        """The work of configurations [start, stop)."""
        q = self.q[start:stop]
        culler = culling.culler_for(self.model)
        if culler is not None and self.candidates is not None:
            return culler.collision_work(q, self.scene, self.safety_margin, self.model.n_links,
                                         link_collided=self.link_collided, max_samples=self.max_samples,
                                         candidates=self.candidates.configs(start, stop))
        samples = q.shape[0] * self.scene.n_points
        if samples > self.max_samples:
            raise ResourceExhausted(
                f"q: B x N = {q.shape[0]} x {self.scene.n_points} samples (the scene's points), over "
                f"the server's limit of {self.max_samples} per request; split the request")
        points = torch.from_numpy(self.scene.points)
        if self.model.device.type != "cpu":
            points = points.to(self.model.device)
        return CollisionWork(q, points, safety_margin=self.safety_margin, n_links=self.model.n_links,
                             link_collided=self.link_collided)

    @property
    def work(self) -> Any:
        """One work for every configuration (streams)."""
        work = self.work_for(0, self.q.shape[0])
        return _StopAtFirst(work) if self.stop_at_first else work


def decode_scene_collision(request: pb.CheckCollisionRequest, registry: ModelRegistry, limits: wire.Limits,
                           store: SceneStore, owner: str, prefix: str = "") -> SceneCollisionQuery:
    """Validate a CheckCollisionRequest with scene_id (or stop_at_first_collision without
    one: then its obstacle_points are a scene of the call's own)."""
    if request.scene_id:
        if request.HasField("obstacle_points") and _has_points(request.obstacle_points):
            raise InvalidArgument(f"{prefix}obstacle_points: must be empty when scene_id is set "
                                  "(the scene's points are the obstacles)")
        scene = store.get(owner, request.scene_id, prefix + "scene_id")
        model = _scene_model(scene, request.model_id, registry, prefix)
        checked = pb.CheckCollisionRequest()
        checked.CopyFrom(request)
        checked.obstacle_points.CopyFrom(_empty_points())
    else:  # stop_at_first_collision on the request's own points: checked as they are
        model = registry.resolve(request.model_id)
        checked = request
        scene = None
    try:
        inputs = wire.check_collision(checked, model.spec, limits, prefix)
    except wire.RequestError as exc:
        raise _service_error(exc) from None
    if scene is None:
        scene = Scene("", owner, model.id, inputs.obstacles, 0, 0.0, math.inf, tree=None)  # type: ignore[arg-type]
    q = torch.from_numpy(inputs.q)
    if model.device.type != "cpu":
        q = q.to(model.device)
    culler = culling.culler_for(model)
    candidates = None if culler is None else culler.scene_candidates(
        q, scene, inputs.safety_margin, limits.max_request_samples)
    return SceneCollisionQuery(model, scene, q, inputs.safety_margin, inputs.link_collided,
                               request.stop_at_first_collision, inputs.q_clamped, limits.max_request_samples,
                               candidates)


def merge(results: list[CollisionResult], n_configs: int, checked: int,
          spans: list[tuple[int, int]]) -> CollisionResult:
    """One CollisionResult of B = ``n_configs`` from the chunks' results (configurations
    ``spans[i]`` in ``results[i]``); configurations from ``checked`` on are not evaluated:
    collided False, min_distance NaN, closest -1, link_collided False."""
    collided = np.zeros(n_configs, bool)
    min_distance = np.full(n_configs, np.nan, np.float32)
    closest_link = np.full(n_configs, -1, np.int32)
    closest_point = np.full(n_configs, -1, np.int32)
    with_links = results[0].link_collided is not None
    link_collided = np.zeros((n_configs, results[0].link_collided.shape[1]), bool) if with_links else None
    for result, (start, stop) in zip(results, spans, strict=True):
        stop = min(stop, checked)
        n = stop - start
        if n <= 0:
            continue
        collided[start:stop] = result.collided[:n]
        min_distance[start:stop] = result.min_distance[:n]
        closest_link[start:stop] = result.closest_link[:n]
        closest_point[start:stop] = result.closest_point[:n]
        if link_collided is not None:
            link_collided[start:stop] = result.link_collided[:n]
    return CollisionResult(collided, min_distance, closest_link, closest_point, link_collided,
                           num_checked=checked)


def chunks(samples: np.ndarray, first: int = FIRST_CHUNK_SAMPLES) -> list[tuple[int, int]]:
    """Configuration ranges [start, stop) covering samples (B,) in order, each taking at
    least ``first``, then twice as many, ... samples (at least one configuration each; the
    configurations that take none ride along for free)."""
    ends, budget, start, total = [], first, 0, np.cumsum(samples)
    while start < samples.size:
        done = total[start - 1] if start else 0
        stop = int(np.searchsorted(total, done + budget, side="left")) + 1
        stop = min(max(stop, start + 1), samples.size)
        ends.append((start, stop))
        start, budget = stop, 2 * budget
    return ends


def check_collision(query: SceneCollisionQuery, compute: Compute) -> CollisionResult:
    """Answer a SceneCollisionQuery: in one work, or with stop_at_first in chunks of growing
    samples (``chunks``) until one collides."""
    n_configs = query.q.shape[0]
    if not query.stop_at_first or n_configs <= 1:
        result = compute(query.work_for(0, n_configs))
        return cut_after_first(result) if query.stop_at_first else result
    results, spans = [], []
    for start, stop in chunks(query.samples_per_config()):
        result = compute(query.work_for(start, stop))
        results.append(result)
        spans.append((start, stop))
        hits = np.flatnonzero(result.collided)
        if hits.size:
            return merge(results, n_configs, start + int(hits[0]) + 1, spans)
    return merge(results, n_configs, n_configs, spans)


def decode_scene_distance(
    request: pb.DistanceRequest, registry: ModelRegistry, limits: wire.Limits, store: SceneStore, owner: str,
    prefix: str = "",
) -> tuple[ServedModel, DistanceWork, bool]:
    """Validate a DistanceRequest with scene_id: (model, work over the scene's points, q_clamped)."""
    if request.point_mode != pb.POINT_MODE_CLOUD:
        raise InvalidArgument(f"{prefix}point_mode: must be POINT_MODE_CLOUD with scene_id "
                              "(the scene's points are a cloud shared by every configuration)")
    if request.HasField("points") and _has_points(request.points):
        raise InvalidArgument(f"{prefix}points: must be empty when scene_id is set")
    scene = store.get(owner, request.scene_id, prefix + "scene_id")
    model = _scene_model(scene, request.model_id, registry, prefix)
    checked = pb.DistanceRequest()
    checked.CopyFrom(request)
    checked.points.CopyFrom(_empty_points())
    try:
        inputs = wire.check_distance(checked, model.spec, limits, prefix)
    except wire.RequestError as exc:
        raise _service_error(exc) from None
    n_configs = inputs.q.shape[0]
    samples = n_configs * scene.n_points
    if samples > limits.max_request_samples:
        raise ResourceExhausted(
            f"{prefix}q: B x N = {n_configs} x {scene.n_points} samples (the scene's points), over the "
            f"server's limit of {limits.max_request_samples} per request; split the request")
    per_sample = 1 if inputs.min_over_links else model.n_links
    floats = per_sample * (1 + model.n_joints * inputs.jacobian + 3 * inputs.point_gradient)
    if samples * (floats * 4 + 4 * inputs.min_over_links) + 4096 > limits.max_message_bytes:
        raise ResourceExhausted(f"{prefix}q: the response would pass the server's message limit of "
                                f"{limits.max_message_bytes / 2**20:.1f} MiB; ask for fewer configurations "
                                "or min_over_links")
    q, points = torch.from_numpy(inputs.q), torch.from_numpy(scene.points)
    if model.device.type != "cpu":
        q, points = q.to(model.device), points.to(model.device)
    work = DistanceWork(q, points, n_links=model.n_links, cloud=True, jacobian=inputs.jacobian,
                        point_gradient=inputs.point_gradient, min_over_links=inputs.min_over_links,
                        smooth_min_temperature=inputs.smooth_min_temperature)
    return model, work, inputs.q_clamped
