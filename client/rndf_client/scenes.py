"""Planning scenes in the SDK: obstacles registered once, queried by handle.

    >>> from rndf_client import DistanceClient
    >>> from rndf_client.scenes import Scene, box, sphere
    >>> with DistanceClient("localhost:50051") as client:                       # doctest: +SKIP
    ...     with Scene.register(client, points, primitives=[box((0.5, 0, 0.3), (0.1, 0.1, 0.1))]) as scene:
    ...         hit = scene.check_collision(q, safety_margin=0.02)             # q (B, m)
    ...         edge = scene.check_collision(states, safety_margin=0.02, stop_at_first_collision=True)
    ...         edge.first_collision                                           # -1: the edge is free

A scene lives in one server's memory: after a restart (or on another replica) its calls
raise NotFound; register it again. It expires ``ttl_s`` after registration or its last
update. Works with `DistanceClient` (synchronous).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from rndf_client import wire
from rndf_client._gen.rndf.v1 import rndf_service_pb2, scene_pb2
from rndf_client._gen.rndf.v1.tensor_pb2 import DATA_TYPE_BOOL, DATA_TYPE_FLOAT32, DATA_TYPE_INT32

__all__ = ["Scene", "SceneCollisionResult", "box", "capsule", "sphere"]


def _vector(v: Sequence[float]) -> scene_pb2.Vector3:
    x, y, z = (float(c) for c in v)
    return scene_pb2.Vector3(x=x, y=y, z=z)


def sphere(center: Sequence[float], radius: float) -> scene_pb2.Primitive:
    """A solid sphere, metres, base frame."""
    return scene_pb2.Primitive(sphere=scene_pb2.Sphere(center=_vector(center), radius=float(radius)))


def box(center: Sequence[float], half_extents: Sequence[float],
        quaternion_wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0)) -> scene_pb2.Primitive:
    """A solid box: centre, half sizes along its axes, orientation (w, x, y, z)."""
    w, x, y, z = (float(c) for c in quaternion_wxyz)
    return scene_pb2.Primitive(box=scene_pb2.Cuboid(
        center=_vector(center), half_extents=_vector(half_extents), qw=w, qx=x, qy=y, qz=z))


def capsule(a: Sequence[float], b: Sequence[float], radius: float) -> scene_pb2.Primitive:
    """A solid capsule around the segment a-b."""
    return scene_pb2.Primitive(capsule=scene_pb2.Capsule(a=_vector(a), b=_vector(b), radius=float(radius)))


@dataclass(frozen=True)
class SceneCollisionResult:
    """CheckCollision on a scene, leading axis (B,).

    collided bool (B,); min_distance float32 (B,) (NaN where not evaluated);
    closest_link, closest_point int32 (B,) (-1 where not evaluated); link_collided bool
    (B, L) or None; first_collision: index of the first configuration that collides, -1
    when none; num_checked: configurations evaluated (B, or first_collision + 1 when
    stop_at_first_collision stopped early).
    """

    collided: np.ndarray
    min_distance: np.ndarray
    closest_link: np.ndarray
    closest_point: np.ndarray
    link_collided: np.ndarray | None
    first_collision: int
    num_checked: int
    model_id: str
    model_version: str
    q_clamped: bool = False


def _points_tensor(points: npt.ArrayLike | None) -> Any:
    array = np.zeros((0, 3), np.float32) if points is None else np.asarray(points, dtype=np.float32)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("points: every value must be finite")
    return wire.encode(np.ascontiguousarray(array))


def _q_tensor(q: npt.ArrayLike) -> Any:
    array = np.asarray(q, dtype=np.float32)
    if array.ndim == 1:
        array = array[None]
    if array.ndim != 2:
        raise ValueError(f"q: expected shape (B, m) or (m,), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("q: every value must be finite")
    return wire.encode(np.ascontiguousarray(array))


class Scene:
    """A registered scene on one client's server. Use `Scene.register`."""

    def __init__(self, client: Any, info: scene_pb2.SceneInfo) -> None:
        self._client = client
        self._info = info

    # --- lifetime -----------------------------------------------------------------------------
    @classmethod
    def register(
        cls,
        client: Any,
        points: npt.ArrayLike | None = None,
        *,
        primitives: Sequence[scene_pb2.Primitive] = (),
        primitive_spacing: float = 0.0,
        ttl_s: float = 0.0,
        model_id: str | None = None,
        timeout: float | None = None,
    ) -> Scene:
        """Register ``points`` (N, 3) metres, base frame, and ``primitives`` (stored as
        surface points ``primitive_spacing`` apart; 0: the server's 2 cm) for one model."""
        request = scene_pb2.RegisterSceneRequest(
            model_id=model_id or client.model_id or "", points=_points_tensor(points),
            primitives=list(primitives), primitive_spacing=primitive_spacing, ttl_s=ttl_s)
        return cls(client, client._call("RegisterScene", request, timeout).scene)

    def update(
        self,
        points: npt.ArrayLike | None = None,
        *,
        primitives: Sequence[scene_pb2.Primitive] = (),
        replace: bool = False,
        primitive_spacing: float = 0.0,
        ttl_s: float = 0.0,
        timeout: float | None = None,
    ) -> Scene:
        """Add points (and primitives) to the scene, or replace its points; renews its
        lifetime. Returns self."""
        mode = scene_pb2.SCENE_UPDATE_MODE_REPLACE if replace else scene_pb2.SCENE_UPDATE_MODE_ADD
        request = scene_pb2.UpdateSceneRequest(
            scene_id=self.scene_id, mode=mode, points=_points_tensor(points), primitives=list(primitives),
            primitive_spacing=primitive_spacing, ttl_s=ttl_s)
        self._info = self._client._call("UpdateScene", request, timeout).scene
        return self

    def delete(self, *, timeout: float | None = None) -> None:
        """Forget the scene on the server (NotFound if it is gone already)."""
        self._client._call("DeleteScene", scene_pb2.DeleteSceneRequest(scene_id=self.scene_id), timeout)

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        from rndf_client._errors import RndfError

        try:
            self.delete()
        except RndfError:  # expired or the server went away: nothing to forget
            pass

    # --- what the server said -----------------------------------------------------------------
    @property
    def scene_id(self) -> str:
        return self._info.scene_id

    @property
    def model_id(self) -> str:
        return self._info.model_id

    @property
    def num_points(self) -> int:
        return int(self._info.num_points)

    @property
    def revision(self) -> int:
        return int(self._info.revision)

    @property
    def culled(self) -> bool:
        """Whether the server culls this scene's points by link bounding volumes."""
        return bool(self._info.culled)

    def __repr__(self) -> str:
        return f"Scene({self.scene_id!r}, model={self.model_id!r}, points={self.num_points})"

    # --- queries ------------------------------------------------------------------------------
    def collision_request(self, q: npt.ArrayLike, *, safety_margin: float = 0.0, link_collided: bool = False,
                          stop_at_first_collision: bool = False,
                          strict_joint_limits: bool = False) -> rndf_service_pb2.CheckCollisionRequest:
        """The CheckCollisionRequest of `check_collision` (for streams and tests)."""
        if not (math.isfinite(safety_margin) and safety_margin >= 0):
            raise ValueError(f"safety_margin: must be finite and >= 0 metres, got {safety_margin}")
        return rndf_service_pb2.CheckCollisionRequest(
            q=_q_tensor(q), scene_id=self.scene_id, safety_margin=float(safety_margin),
            return_link_collided=link_collided, stop_at_first_collision=stop_at_first_collision,
            strict_joint_limits=strict_joint_limits)

    def check_collision(
        self,
        q: npt.ArrayLike,
        *,
        safety_margin: float = 0.0,
        link_collided: bool = False,
        stop_at_first_collision: bool = False,
        strict_joint_limits: bool = False,
        timeout: float | None = None,
    ) -> SceneCollisionResult:
        """Whether the robot at each configuration of q (B, m) (or (m,)) comes within
        ``safety_margin`` of the scene; with ``stop_at_first_collision`` the configurations
        are evaluated in order up to the first that collides."""
        request = self.collision_request(
            q, safety_margin=safety_margin, link_collided=link_collided,
            stop_at_first_collision=stop_at_first_collision, strict_joint_limits=strict_joint_limits)
        response = self._client._call("CheckCollision", request, timeout)
        return parse_collision(response, request.q.shape[0], link_collided)


def parse_collision(response: rndf_service_pb2.CheckCollisionResponse, n_configs: int,
                    link_collided: bool) -> SceneCollisionResult:
    """Decode a CheckCollisionResponse of B = ``n_configs``."""
    b = n_configs

    def field(name: str, shape: tuple[Any, ...], dtype: int) -> np.ndarray:
        return wire.decode(getattr(response, name), expected_shape=shape, name=name, expected_dtype=dtype)

    return SceneCollisionResult(
        collided=field("collided", (b,), DATA_TYPE_BOOL),
        min_distance=field("min_distance", (b,), DATA_TYPE_FLOAT32),
        closest_link=field("closest_link", (b,), DATA_TYPE_INT32),
        closest_point=field("closest_point", (b,), DATA_TYPE_INT32),
        link_collided=field("link_collided", (b, "L"), DATA_TYPE_BOOL) if link_collided else None,
        first_collision=int(response.first_collision),
        num_checked=int(response.num_checked),
        model_id=response.model_id,
        model_version=response.model_version,
        q_clamped=response.q_clamped,
    )
