"""Culling a scene's points by the model's link bounding volumes (``rndf.bounds``).

For configuration b, FK (``chain_poses``) puts every link's spheres in the base frame; the
scene's KD-tree gives the points within r_s + threshold of each sphere centre, with

    threshold = safety_margin + slack      (slack: the allowance for model error, rndf.bounds)

and only those (configuration, point) pairs, the *candidates*, go through the network. A
point outside every such ball is farther than the threshold from the spheres of every link,
so farther than the threshold from the robot (the spheres hold each link's solid): its true
distance exceeds margin + slack, and for a model whose error is below the slack the
network's answer for it is above the margin too. Hence, for such a model:

- ``collided`` and ``link_collided`` are exactly those of the unculled path, and
- ``min_distance`` equals the unculled one wherever that is below the margin: the point
  and link attaining it are candidates, whose outputs are the same network rows.

Above the margin ``min_distance`` is a lower bound: the smallest of the candidates'
network distances and the culled points' bound (at least the threshold; with no
candidates, the exact distance from the nearest point to the nearest sphere, from the tree).
``closest_point`` and ``closest_link`` are those of whichever attains it.
"""

from __future__ import annotations

import itertools
import logging
import threading
import weakref
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from rndf import scene_cull
from rndf.bounds import LinkBounds, default_slack
from rndf.native import NativeUnavailable
from rndf_server.chain_poses import ChainPoses
from rndf_server.compute import CollisionResult, Kind, Outputs
from rndf_server.errors import ResourceExhausted
from rndf_server.registry import ServedModel
from rndf_server.scenes import Scene

__all__ = ["Candidates", "CulledCollisionWork", "LinkCuller", "culler_for"]

logger = logging.getLogger(__name__)

_cullers: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_NONE = object()  # cached: the model has no bounds
_lock = threading.Lock()
_NEAREST = 16  # neighbours per sphere asked of the tree at once; more by a ball query


def culler_for(model: ServedModel) -> LinkCuller | None:
    """The model's culler, None where its checkpoint records no link bounds (or they do
    not fit its robot, e.g. a composite model). Built once per served model."""
    with _lock:
        culler = _cullers.get(model)
    if culler is None:
        bounds = getattr(model.checkpoint, "link_bounds", None)
        try:
            culler = _NONE if bounds is None else LinkCuller(model, bounds)
        except (ValueError, AttributeError, KeyError):  # bounds that do not fit this model's robot
            logger.warning("model %s: link_bounds do not fit its robot; served without culling", model.id)
            culler = _NONE
        with _lock:
            _cullers[model] = culler
    return None if culler is _NONE else culler


@dataclass(frozen=True)
class Candidates:
    """Which samples of B configurations against N points are evaluated.

    config_index, point_index: (K,) int64, sorted by configuration then point.
    starts: (B + 1,) int64, configuration b's candidates are [starts[b], starts[b + 1]).
    bound: (B,) float64 exact distance from the nearest point to the nearest sphere (+inf
        without points); bound_point, bound_link: (B,) int32 its point and link (-1 without).
    """

    config_index: np.ndarray
    point_index: np.ndarray
    starts: np.ndarray
    bound: np.ndarray
    bound_point: np.ndarray
    bound_link: np.ndarray

    def configs(self, start: int, stop: int) -> Candidates:
        """The candidates of configurations [start, stop), renumbered from 0."""
        lo, hi = self.starts[start], self.starts[stop]
        return Candidates(self.config_index[lo:hi] - start, self.point_index[lo:hi],
                          self.starts[start:stop + 1] - lo, self.bound[start:stop],
                          self.bound_point[start:stop], self.bound_link[start:stop])


class LinkCuller:
    """One model's spheres and FK. Raises ValueError if the bounds do not fit the model."""

    def __init__(self, model: ServedModel, bounds: LinkBounds) -> None:
        names = tuple(model.robot.link_names)
        missing = [n for n in names if n not in bounds.links]
        if missing:
            raise ValueError(f"link_bounds lack links {missing}")
        # the recorded slack, or more where the evaluation recorded since asks for more
        self.slack_m = max(bounds.slack_m, default_slack(model.evaluation))
        self.poses = ChainPoses(model.robot.urdf_text, model.robot.joint_names, names)
        self.centers = np.concatenate([bounds.links[n].centers for n in names])  # (S, 3) link frames
        self.radii = np.concatenate([bounds.links[n].radii for n in names])  # (S,)
        self.sphere_link = np.concatenate(
            [np.full(bounds.links[n].radii.size, i) for i, n in enumerate(names)])  # (S,)
        # the compiled culling (rndf.scene_cull) for scenes with a grid; None: numpy throughout
        self.native: scene_cull.SphereChain | None = None
        try:
            self.native = scene_cull.SphereChain(self.poses.program(), self.sphere_link, self.centers,
                                                 self.radii)
        except NativeUnavailable as exc:
            logger.info("model %s: scenes culled by the numpy path (%s)", model.id, exc)

    def world_spheres(self, q: np.ndarray) -> np.ndarray:
        """q (B, m) -> sphere centres in the base frame (B, S, 3)."""
        T = self.poses(q)[:, self.sphere_link]  # (B, S, 4, 4)
        return np.einsum("bsij,sj->bsi", T[..., :3, :3], self.centers) + T[..., :3, 3]

    def candidates(self, q: np.ndarray, tree: cKDTree | None, n_points: int, threshold: float) -> Candidates:
        """The pairs of q (B, m) and the tree's points that culling keeps at ``threshold``.

        One k-nearest query of every sphere centre finds the points within r_s + threshold
        of sphere s (and the nearest point, for the bound); a sphere whose k nearest are all
        within reach asks the tree for all of its points. No loop over configurations.
        """
        n_configs, n_spheres = q.shape[0], self.radii.size
        if n_points == 0 or tree is None or n_configs == 0:
            empty = np.zeros(0, np.int64)
            return Candidates(empty, empty, np.zeros(n_configs + 1, np.int64), np.full(n_configs, np.inf),
                              np.full(n_configs, -1, np.int32), np.full(n_configs, -1, np.int32))
        centers = self.world_spheres(q).reshape(-1, 3)  # (B * S, 3)
        reach = np.tile(self.radii + threshold, n_configs)  # (B * S,)
        k = min(_NEAREST, n_points)
        gap, nearest = tree.query(centers, k=k)  # (B * S, k), nearest first
        gap, nearest = gap.reshape(-1, k), nearest.reshape(-1, k)
        within = gap <= reach[:, None]  # (B * S, k)
        rows, cols = np.nonzero(within)
        key = rows // n_spheres * n_points + nearest[rows, cols]  # config * N + point
        full = np.flatnonzero(within[:, -1]) if k < n_points else ()  # the k nearest were not all there is
        if len(full):  # all of those spheres' points by one ball query (a call per sphere cost ~20 us each)
            balls = tree.query_ball_point(centers[full], reach[full], return_sorted=False)
            counts = np.fromiter(map(len, balls), np.int64, count=len(balls))
            points = np.fromiter(itertools.chain.from_iterable(balls), np.int64, count=int(counts.sum()))
            key = np.concatenate([key, np.repeat(full // n_spheres * n_points, counts) + points])
        key = np.unique(key)  # sorted by configuration, then point
        config_index, point_index = key // n_points, key % n_points
        counts = np.bincount(config_index, minlength=n_configs)
        # the nearest point to the nearest sphere, exact
        first = gap[:, 0] - np.tile(self.radii, n_configs)  # (B * S,)
        first_point = nearest[:, 0]
        first = first.reshape(n_configs, n_spheres)
        which = first.argmin(axis=1)  # (B,) the sphere nearest to any point
        b = np.arange(n_configs)
        return Candidates(
            config_index, point_index, np.concatenate([[0], np.cumsum(counts)]), first[b, which],
            first_point.reshape(n_configs, n_spheres)[b, which].astype(np.int32),
            self.sphere_link[which].astype(np.int32),
        )

    def grid_candidates(self, q: np.ndarray, grid: scene_cull.SceneGrid, threshold: float,
                        max_samples: int) -> Candidates:
        """``candidates`` by the compiled culling on a scene's grid (the same answer): one C
        call for FK, the spheres' bounds, the scan of the cells within reach and the exact
        bound. Raises ResourceExhausted beyond ``max_samples`` pairs."""
        assert self.native is not None
        try:
            culled = self.native.cull(grid, q, threshold, max_samples)
        except scene_cull.TooManyCandidates as exc:
            raise ResourceExhausted(_too_many(f"at least {exc.at_least}", max_samples)) from None
        counts = np.diff(culled.starts)
        return Candidates(np.repeat(np.arange(q.shape[0], dtype=np.int64), counts), culled.point,
                          culled.starts, culled.bound, culled.bound_point, culled.bound_link)

    def scene_candidates(self, q: Tensor, scene: Scene, safety_margin: float, max_samples: int) -> Candidates:
        """The candidates of q (B, m) against ``scene`` at the margin's threshold: compiled
        where the scene has a grid, else by the KD-tree. Raises ResourceExhausted beyond
        ``max_samples`` pairs."""
        q_host = q.detach().cpu().numpy().astype(np.float64)
        threshold = safety_margin + self.slack_m
        if self.native is not None and scene.grid is not None and q_host.shape[0]:
            return self.grid_candidates(q_host, scene.grid, threshold, max_samples)
        tree = scene.tree if scene.tree is not None or scene.n_points == 0 else cKDTree(scene.points)
        candidates = self.candidates(q_host, tree, scene.n_points, threshold)
        if candidates.config_index.size > max_samples:
            raise ResourceExhausted(_too_many(str(candidates.config_index.size), max_samples))
        return candidates

    def collision_work(self, q: Tensor, scene: Scene, safety_margin: float, n_links: int, *,
                       link_collided: bool, max_samples: int,
                       candidates: Candidates | None = None) -> CulledCollisionWork:
        """The CulledCollisionWork of q (B, m) against ``scene`` (``candidates``: those of q,
        from ``scene_candidates``, when known already)."""
        if candidates is None:
            candidates = self.scene_candidates(q, scene, safety_margin, max_samples)
        points = torch.from_numpy(scene.points)
        if q.device.type != "cpu":
            points = points.to(q.device)
        return CulledCollisionWork(q, points, candidates, safety_margin, safety_margin + self.slack_m,
                                   n_links, link_collided)


def _too_many(count: str, max_samples: int) -> str:
    return (f"q: {count} (configuration, point) pairs within reach of the robot, over the server's "
            f"limit of {max_samples} per request; split the request")


class CulledCollisionWork:
    """A CheckCollision over the candidates only (the ``compute`` Work protocol; it shares
    passes with other collision works). Shapes as in ``compute.CollisionResult``."""

    kind = Kind(False, False)

    def __init__(self, q: Tensor, points: Tensor, candidates: Candidates, safety_margin: float,
                 threshold: float, n_links: int, link_collided: bool) -> None:
        self.q, self.points, self.candidates = q, points, candidates
        self.safety_margin, self.threshold = float(safety_margin), float(threshold)
        self.n_samples = int(candidates.config_index.size)
        self._on_cpu = q.device.type == "cpu"
        if self._on_cpu:  # gathered by numpy: torch's indexing of a small pass costs ~10x its dispatch
            self._q_host, self._points_host = q.numpy(), points.numpy()
        else:
            self._config = torch.from_numpy(candidates.config_index).to(q.device)
            self._point = torch.from_numpy(candidates.point_index).to(q.device)
        n_configs = q.shape[0]
        self._min = np.full(n_configs, np.inf, np.float32)
        self._link = np.full(n_configs, -1, np.int32)
        self._closest = np.full(n_configs, -1, np.int32)
        self._link_min = np.full((n_configs, n_links), np.inf, np.float32) if link_collided else None

    def inputs(self, start: int, stop: int) -> tuple[Tensor, Tensor]:
        """q (k, m), p (k, 3) of candidates [start, stop)."""
        if self._on_cpu:
            cand = self.candidates
            return (torch.from_numpy(self._q_host[cand.config_index[start:stop]]),
                    torch.from_numpy(self._points_host[cand.point_index[start:stop]]))
        return self.q[self._config[start:stop]], self.points[self._point[start:stop]]

    def accept(self, start: int, stop: int, out: Outputs) -> None:
        """Fold d (k, L) of candidates [start, stop) into their configurations' minima."""
        d = out.d.detach().cpu().numpy() if out.d.device.type != "cpu" else out.d.detach().numpy()
        configs = self.candidates.config_index[start:stop]
        d_point, link = d.min(axis=1), d.argmin(axis=1)  # (k,): the first link on ties
        # the candidates are sorted by configuration: segments of equal configs
        seg = np.flatnonzero(np.diff(configs, prepend=-1))  # first row of each segment
        seg_config = configs[seg]
        best = np.minimum.reduceat(d_point, seg)  # (segments,)
        # the first row of each segment attaining its minimum (the lowest point index)
        is_best = d_point == np.repeat(best, np.diff(np.append(seg, configs.size)))
        hit_rows = np.flatnonzero(is_best)
        _, first = np.unique(np.searchsorted(seg, hit_rows, side="right") - 1, return_index=True)
        rows = hit_rows[first]
        better = best < self._min[seg_config]  # strict: earlier samples win ties
        c = seg_config[better]
        self._min[c] = best[better]
        self._link[c] = link[rows[better]]
        self._closest[c] = self.candidates.point_index[start + rows[better]]
        if self._link_min is not None:
            per_link = np.minimum.reduceat(d, seg, axis=0)  # (segments, L)
            self._link_min[seg_config] = np.minimum(self._link_min[seg_config], per_link)

    def result(self) -> CollisionResult:
        cand, margin = self.candidates, self.safety_margin
        n_configs = self._min.shape[0]
        n_points = self.points.shape[0]
        culled_some = np.diff(cand.starts) < n_points  # (B,)
        # what the culled points are known to be beyond: the threshold (their spheres are
        # farther), or the exact sphere distance of the nearest point when it is farther still
        culled_bound = np.where(culled_some, np.maximum(cand.bound, self.threshold), np.inf)
        use_bound = culled_bound < self._min
        min_distance = np.where(use_bound, culled_bound, self._min).astype(np.float32)
        link = np.where(use_bound, cand.bound_link, self._link).astype(np.int32)
        point = np.where(use_bound, cand.bound_point, self._closest).astype(np.int32)
        link_min = self._link_min
        return CollisionResult(
            collided=min_distance < margin,
            min_distance=min_distance,
            closest_link=link,
            closest_point=point,
            link_collided=None if link_min is None else link_min[:n_configs] < margin,
        )

