"""Culling a planning scene's points by a model's link bounding spheres, compiled
(``rndf/csrc/scene_cull.c``): what the server's collision path does for every call on a
registered scene (``server/rndf_server/culling.py``, whose numpy path gives the same answers).

    grid = SceneGrid(points)                     # once per scene revision: points (N, 3)
    chain = SphereChain(program, spheres)        # once per model: its FK program and spheres
    out = chain.cull(grid, q, threshold)         # q (B, m) -> Culled: per configuration the
                                                 # points within r_s + threshold of a sphere,
                                                 # and the exact bound min_s,p |p - c_s| - r_s

One call does, per configuration, the links' poses, the spheres' centres, a lower bound of
each sphere's distance to the points from the grid (most spheres stop there), a scan of the
cells within reach of the others, and the exact nearest point where the bound needs it:
tens of microseconds where the numpy path's FK, KD-tree queries and set operations take
several hundred (docs/planning.md). The library is compiled on first use like the native
kernel (``rndf.native.compile_shared``); ``available()`` says whether it could be, and the
server falls back to the numpy path where not (``RNDF_NATIVE_CULL=0`` chooses that path, as
``RNDF_NATIVE=0`` turns off all compiled code).

The grid: the points' bounding box in cubic cells of ``BASE_CELL_M`` (coarser for a large
box, to stay within ``MAX_CELLS``), the points sorted by cell, and per cell a lower bound of
the distance from its centre to the nearest point (the Euclidean distance transform of the
occupied cells, less the half diagonal of a cell) and a point of the nearest occupied cell.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt  # imported with the module, not in a first call

from rndf.native import NativeUnavailable, compile_shared, native_cache, native_enabled

__all__ = ["BASE_CELL_M", "MAX_CELLS", "ChainProgram", "Culled", "SceneGrid", "SphereChain",
           "TooManyCandidates", "available"]

logger = logging.getLogger(__name__)

BASE_CELL_M = 0.1  # the grid's cell edge, m (coarser where the scene's box needs more than MAX_CELLS)
MAX_CELLS = 1 << 17  # per scene: 131,072 cells hold about 1.5 MB of bounds and offsets
_ABI = 2  # scene_cull.c's RNDF_CULL_ABI
_SOURCE = Path(__file__).with_name("csrc") / "scene_cull.c"
_FLAGS = ["-O2", "-march=native", "-std=gnu11", "-ffp-contract=off", "-fPIC", "-shared"]
_KINDS = {"fixed": 0, "revolute": 1, "continuous": 1, "prismatic": 2}

_P = ctypes.c_void_p


class _Chain(ctypes.Structure):
    _fields_ = [("n_steps", ctypes.c_int), ("n_slots", ctypes.c_int), ("n_joints", ctypes.c_int),
                ("n_spheres", ctypes.c_int), ("parent", _P), ("origin", _P), ("kind", _P), ("axis", _P),
                ("column", _P), ("sphere_slot", _P), ("sphere_link", _P), ("center", _P), ("radius", _P)]


class _Grid(ctypes.Structure):
    _fields_ = [("dims", ctypes.c_int * 3), ("n_points", ctypes.c_int), ("lo", ctypes.c_double * 3),
                ("h", ctypes.c_double), ("hi", ctypes.c_double * 3),
                ("cell_start", _P), ("xyz", _P), ("index", _P), ("lower", _P), ("near", _P)]


_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_failure: str | None = None


def _load() -> ctypes.CDLL:
    """Compile (once per source, compiler and CPU) and load the library; NativeUnavailable
    says why it cannot be (remembered: the build is not retried in this process)."""
    global _library, _failure
    with _lock:
        if _library is not None:
            return _library
        if _failure is not None:
            raise NativeUnavailable(_failure)
        try:
            if not native_enabled():
                raise NativeUnavailable("native code is turned off (RNDF_NATIVE=0)")
            if os.environ.get("RNDF_NATIVE_CULL", "1") == "0":
                raise NativeUnavailable("the compiled scene culling is turned off (RNDF_NATIVE_CULL=0)")
            lib = compile_shared("scene_cull", (_SOURCE,), native_cache(), _FLAGS)
            lib.rndf_cull_abi.restype = ctypes.c_int
            lib.rndf_cull_sizeof_chain.restype = ctypes.c_long
            lib.rndf_cull_sizeof_grid.restype = ctypes.c_long
            built = (lib.rndf_cull_abi(), lib.rndf_cull_sizeof_chain(), lib.rndf_cull_sizeof_grid())
            expected = (_ABI, ctypes.sizeof(_Chain), ctypes.sizeof(_Grid))
            if built != expected:
                raise NativeUnavailable(f"{lib._name} reports (ABI, sizeof chain, sizeof grid) {built}, "
                                        f"rndf.scene_cull expects {expected}")
            lib.rndf_cull.restype = ctypes.c_long
            lib.rndf_cull.argtypes = [ctypes.POINTER(_Chain), ctypes.POINTER(_Grid), ctypes.c_long, _P,
                                      ctypes.c_double, ctypes.c_long, _P, _P, _P, _P, _P, _P]
        except NativeUnavailable as exc:
            _failure = str(exc)
            raise
        _library = lib
        return lib


def available() -> bool:
    """Whether the compiled culling can be used here (compiled on the first call; why not
    is logged once)."""
    if _library is not None:
        return True
    first = _failure is None
    try:
        _load()
    except NativeUnavailable as exc:
        if first:
            logger.info("compiled scene culling unavailable, the numpy path serves: %s", exc)
        return False
    return True


def _address(array: np.ndarray) -> int:
    return array.ctypes.data


class SceneGrid:
    """A scene's points (N >= 1, 3) in cells, for ``SphereChain.cull``. Immutable."""

    def __init__(self, points: np.ndarray) -> None:
        xyz = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if xyz.shape[0] == 0:
            raise ValueError("a grid needs at least one point")
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        extent = hi - lo
        h = BASE_CELL_M
        while True:
            dims = (np.floor(extent / h) + 1).astype(np.int64)
            if int(dims.prod()) <= MAX_CELLS:
                break
            h *= 1.25
        cell = np.minimum(np.floor((xyz - lo) / h).astype(np.int64), dims - 1)  # (N, 3)
        flat = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
        order = np.argsort(flat, kind="stable")
        counts = np.bincount(flat, minlength=int(dims.prod()))
        self.cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)  # (cells + 1,)
        self.xyz = np.ascontiguousarray(xyz[order])  # (N, 3) in cell order
        self.index = order.astype(np.int32)  # (N,) their indices in the scene
        occupied = (counts > 0).reshape(tuple(dims))
        # distance from each cell's centre to the nearest occupied cell's centre, and that cell
        gap, nearest = distance_transform_edt(~occupied, sampling=h, return_indices=True)
        # a point lies within half a diagonal of its cell's centre; 1 um for float32's rounding
        self.lower = np.maximum(gap - h * math.sqrt(3) / 2 - 1e-6, 0.0).astype(np.float32).ravel()
        nearest_flat = (nearest[0] * dims[1] + nearest[1]) * dims[2] + nearest[2]
        self.near = self.cell_start[nearest_flat.ravel()].astype(np.int32)  # a point of that cell
        self.cell_m, self.dims, self.n_points = float(h), tuple(int(d) for d in dims), int(xyz.shape[0])
        s = _Grid()
        s.dims[:] = self.dims
        s.n_points = self.n_points
        s.lo[:], s.hi[:] = lo.tolist(), hi.tolist()
        s.h = self.cell_m
        s.cell_start, s.xyz, s.index = _address(self.cell_start), _address(self.xyz), _address(self.index)
        s.lower, s.near = _address(self.lower), _address(self.near)
        self._struct = s  # points into the arrays above, which it keeps alive with self


@dataclass(frozen=True)
class ChainProgram:
    """A robot's links' poses as a joint program (what ``server/rndf_server/chain_poses``
    walks): step i puts frame slot i + 1 at frame ``parent[i]`` times ``origin[i]`` times the
    joint's motion about (revolute) or along (prismatic) ``axis[i]`` by q[:, column[i]]."""

    n_joints: int
    parent: np.ndarray  # (J,) int
    origin: np.ndarray  # (J, 4, 4)
    kind: tuple[str, ...]  # (J,) fixed, revolute, continuous, prismatic
    axis: np.ndarray  # (J, 3) unit
    column: np.ndarray  # (J,) int, -1 for fixed joints
    link_slot: np.ndarray  # (L,) the frame slot of each of the model's links


class TooManyCandidates(Exception):
    """More (configuration, point) pairs than allowed; ``at_least`` of them."""

    def __init__(self, at_least: int) -> None:
        super().__init__(f"at least {at_least} candidate pairs")
        self.at_least = at_least


@dataclass(frozen=True)
class Culled:
    """One call's answer for B configurations: ``point`` (K,) int64 the candidates' scene
    indices, configuration b's at [starts[b], starts[b + 1]) sorted; ``bound`` (B,) float64,
    ``bound_point`` and ``bound_link`` (B,) int32 (see the module docstring)."""

    point: np.ndarray
    starts: np.ndarray
    bound: np.ndarray
    bound_point: np.ndarray
    bound_link: np.ndarray


class SphereChain:
    """One model's joint program and bounding spheres (``centers`` (S, 3) in the frames of
    links ``sphere_link`` (S,), ``radii`` (S,)), compiled culling. Raises NativeUnavailable."""

    def __init__(self, program: ChainProgram, sphere_link: np.ndarray, centers: np.ndarray,
                 radii: np.ndarray) -> None:
        self._lib = _load()
        n_steps = len(program.kind)
        self.parent = np.ascontiguousarray(program.parent, dtype=np.int32)
        self.origin = np.ascontiguousarray(program.origin, dtype=np.float64).reshape(n_steps, 4, 4)
        self.kind = np.array([_KINDS[k] for k in program.kind], dtype=np.int32)
        self.axis = np.ascontiguousarray(program.axis, dtype=np.float64).reshape(n_steps, 3)
        self.column = np.ascontiguousarray(program.column, dtype=np.int32)
        sphere_link = np.asarray(sphere_link, dtype=np.int64)
        self.sphere_slot = np.ascontiguousarray(np.asarray(program.link_slot)[sphere_link], dtype=np.int32)
        self.sphere_link = np.ascontiguousarray(sphere_link, dtype=np.int32)
        self.centers = np.ascontiguousarray(centers, dtype=np.float64).reshape(-1, 3)
        self.radii = np.ascontiguousarray(radii, dtype=np.float64)
        if not (len(self.sphere_slot) == len(self.centers) == len(self.radii)):
            raise ValueError("sphere_link, centers and radii must have one entry per sphere")
        if np.any(self.column[self.kind != 0] < 0) or np.any(self.column >= program.n_joints):
            raise ValueError("every moving joint needs a column of q")
        self.n_joints = int(program.n_joints)
        s = _Chain()
        s.n_steps, s.n_slots, s.n_joints = n_steps, n_steps + 1, self.n_joints
        s.n_spheres = len(self.radii)
        for name in ("parent", "origin", "kind", "axis", "column", "sphere_slot", "sphere_link"):
            setattr(s, name, _address(getattr(self, name)))
        s.center, s.radius = _address(self.centers), _address(self.radii)
        self._struct = s
        self._capacity = 1024

    def cull(self, grid: SceneGrid, q: np.ndarray, threshold: float, max_candidates: int) -> Culled:
        """The candidates and bounds of q (B, m) against ``grid`` at ``threshold``. Raises
        TooManyCandidates beyond ``max_candidates`` pairs."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.n_joints:
            raise ValueError(f"q must be (B, {self.n_joints}), got {q.shape}")
        n = q.shape[0]
        # the outputs in three buffers (each address costs a ctypes lookup): starts (B + 1)
        # and needed (1); bound (B); bound_point (B) and bound_link (B)
        longs, bound, ints = np.empty(n + 2, np.int64), np.empty(n, np.float64), np.empty(2 * n, np.int32)
        longs_at, ints_at = _address(longs), _address(ints)
        capacity = self._capacity
        while True:
            point = np.empty(capacity, np.int64)
            total = self._lib.rndf_cull(
                ctypes.byref(self._struct), ctypes.byref(grid._struct), n, _address(q), float(threshold),
                capacity, _address(point), longs_at, _address(bound), ints_at, ints_at + 4 * n,
                longs_at + 8 * (n + 1))
            if total >= 0:
                break
            if total == -2:
                raise MemoryError("scene culling could not allocate its scratch")
            # more than `capacity` distinct pairs; `needed` counts them up to the spheres' count
            # times over. Beyond max_candidates the request is refused, so no buffer larger
            # than that is ever asked for, whatever the request
            needed, spheres = int(longs[n + 1]), max(1, len(self.radii))
            if capacity >= max_candidates:
                raise TooManyCandidates(max(capacity + 1, needed // spheres))
            capacity = min(needed, max_candidates)
        if total > max_candidates:
            raise TooManyCandidates(int(total))
        self._capacity = max(self._capacity, min(capacity, 1 << 20))  # racing threads: either value is fine
        return Culled(point[:total], longs[: n + 1], bound, ints[:n], ints[n:])
