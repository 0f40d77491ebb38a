"""Planning scenes: obstacle sets registered once, held in memory and named by a scene_id.

A ``Scene`` holds one model's obstacle points (N, 3) float32 in that robot's base frame, a
KD-tree over them and their grid for the compiled culling (``rndf.scene_cull``; both built
at registration and at each update, outside the store's lock; culling queries one) and its
owner: the sha256 of the bearer token that registered it ("" without one), so that where
tokens are configured no other token can see it (NOT_FOUND, as for an unknown id). Scenes
expire ``ttl_s`` after registration or their last update and are gone after a restart.

``SceneStore`` bounds the points per scene and the number of live scenes
(RESOURCE_EXHAUSTED beyond them). It is thread-safe; a Scene is immutable (an update makes
a new one), so a query holding one is never affected by an update meanwhile.
"""

from __future__ import annotations

import hashlib
import math
import secrets
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from rndf import scene_cull
from rndf_server.errors import InvalidArgument, NotFound, ResourceExhausted

__all__ = ["Scene", "SceneLimits", "SceneStore", "owner_of"]

_ID_BYTES = 16  # a scene_id is 22 url-safe characters of 128 random bits


def owner_of(metadata: Iterable[tuple[str, str | bytes]] | None) -> str:
    """The owner key of a call: sha256 of its bearer token, "" without one."""
    for key, value in metadata or ():
        if key == "authorization":
            text = value.decode() if isinstance(value, bytes) else value
            return hashlib.sha256(text.strip().encode()).hexdigest()
    return ""


@dataclass(frozen=True)
class SceneLimits:
    """The server's bounds on scenes."""

    max_scenes: int = 64  # live scenes on the server, all owners together
    max_points: int = 200_000  # points per scene (given plus primitive surface points)
    default_ttl_s: float = 600.0  # lifetime when a request leaves ttl_s 0
    max_ttl_s: float = 86_400.0

    def __post_init__(self) -> None:
        if self.max_scenes < 1 or self.max_points < 1:
            raise ValueError("max_scenes and max_scene_points must be >= 1")
        if not 0 < self.default_ttl_s <= self.max_ttl_s:
            raise ValueError("scene_ttl_s must be > 0 and at most max_scene_ttl_s")


@dataclass(frozen=True, eq=False)
class Scene:
    """One registered obstacle set: points (N, 3) float32, base frame of ``model_id``."""

    scene_id: str
    owner: str
    model_id: str
    points: np.ndarray
    revision: int
    ttl_s: float
    expires_at: float  # the store's clock
    tree: cKDTree = field(repr=False)
    # the points in cells for the compiled culling; None where it is unavailable (the tree serves)
    grid: scene_cull.SceneGrid | None = field(default=None, repr=False)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


def _index(points: np.ndarray) -> tuple[cKDTree, scene_cull.SceneGrid | None]:
    """The KD-tree and, where the compiled culling is available, the grid of ``points``."""
    tree = cKDTree(points.astype(np.float64), balanced_tree=False, compact_nodes=False)
    grid = scene_cull.SceneGrid(points) if len(points) and scene_cull.available() else None
    return tree, grid


class SceneStore:
    """The server's scenes, by id. ``clock`` is time.monotonic unless a test gives another."""

    def __init__(
        self, limits: SceneLimits | None = None, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.limits = limits or SceneLimits()
        self._clock = clock
        self._scenes: dict[str, Scene] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            self._expire(self._clock())
            return len(self._scenes)

    def ttl(self, ttl_s: float, field_name: str, default: float | None = None) -> float:
        """A request's ttl_s: 0 is ``default`` (the server's default), else (0, max]."""
        if ttl_s == 0:
            return self.limits.default_ttl_s if default is None else default
        if not math.isfinite(ttl_s) or ttl_s < 0 or ttl_s > self.limits.max_ttl_s:
            raise InvalidArgument(
                f"{field_name}: must be 0 (the default, {self.limits.default_ttl_s:g} s) or in "
                f"(0, {self.limits.max_ttl_s:g}] seconds, got {ttl_s}")
        return float(ttl_s)

    def check_points(self, n_points: int, field_name: str) -> None:
        if n_points > self.limits.max_points:
            raise ResourceExhausted(
                f"{field_name}: {n_points} points, over the server's limit of {self.limits.max_points} "
                "per scene; subsample the cloud or split it into scenes")

    def _expire(self, now: float) -> None:
        for scene_id in [s.scene_id for s in self._scenes.values() if s.expires_at <= now]:
            del self._scenes[scene_id]

    def register(self, owner: str, model_id: str, points: np.ndarray, ttl_s: float) -> Scene:
        """Store ``points`` (N, 3) float32 as a new scene. Raises ResourceExhausted."""
        self.check_points(points.shape[0], "points")
        tree, grid = _index(points)  # outside the lock: O(N log N)
        with self._lock:
            now = self._clock()
            self._expire(now)
            if len(self._scenes) >= self.limits.max_scenes:
                raise ResourceExhausted(
                    f"{len(self._scenes)} scenes are registered, the server's limit "
                    f"(--max-scenes {self.limits.max_scenes}); delete scenes you no longer use "
                    "(DeleteScene) or let them expire")
            scene_id = secrets.token_urlsafe(_ID_BYTES)
            scene = Scene(scene_id, owner, model_id, points, 1, ttl_s, now + ttl_s, tree, grid)
            self._scenes[scene_id] = scene
            return scene

    def get(self, owner: str, scene_id: str, field_name: str = "scene_id") -> Scene:
        """The live scene ``scene_id`` of ``owner``. Raises NotFound."""
        with self._lock:
            scene = self._scenes.get(scene_id)
            now = self._clock()
            if scene is not None and scene.expires_at <= now:
                del self._scenes[scene_id]
                scene = None
        if scene is None or not secrets.compare_digest(scene.owner, owner):
            shown = scene_id if len(scene_id) <= 64 else scene_id[:64] + "..."
            raise NotFound(
                f"{field_name}: no scene {shown!r} (unknown, expired, deleted, registered with "
                "another token, or the server restarted: scenes live in one server's memory); "
                "register it again")
        return scene

    def update(self, owner: str, scene_id: str, points: np.ndarray, *, replace: bool,
               ttl_s: float | None) -> Scene:
        """Add ``points`` to a scene (or replace its points); renew its lifetime (``ttl_s``,
        None keeps its own). Raises NotFound, ResourceExhausted."""
        old = self.get(owner, scene_id)
        merged = points if replace else np.concatenate([old.points, points])
        self.check_points(merged.shape[0], "points (the scene's with the added ones)")
        tree, grid = _index(merged)
        with self._lock:
            current = self._scenes.get(scene_id)
            if current is None:  # deleted or expired meanwhile
                raise NotFound(f"scene_id: scene {scene_id!r} was deleted or expired during the update")
            if current is not old and not replace:  # another update came first: add to it
                merged = np.concatenate([current.points, points])
                self.check_points(merged.shape[0], "points (the scene's with the added ones)")
                tree, grid = _index(merged)
            ttl = current.ttl_s if ttl_s is None else ttl_s
            scene = Scene(scene_id, owner, current.model_id, merged, current.revision + 1, ttl,
                          self._clock() + ttl, tree, grid)
            self._scenes[scene_id] = scene
            return scene

    def delete(self, owner: str, scene_id: str) -> None:
        """Forget a scene. Raises NotFound."""
        self.get(owner, scene_id)
        with self._lock:
            self._scenes.pop(scene_id, None)

    def remaining_s(self, scene: Scene) -> float:
        return max(0.0, scene.expires_at - self._clock())
