"""The composite's outputs assembled from its parts' in one compiled pass
(``rndf/csrc/composite_glue.c``), for ``rndf.composite.CompositeModel.distance_and_jacobian``.

    glue = composite_glue()                      # None where it cannot be built (or RNDF_NATIVE=0)
    glue.part(part_outputs, link0, joint0, d, dd_dq, dd_dp, pose=frame, moving=moving)

A part's rows of the composite's d (n, L), dd_dq (n, L, m) and dd_dp (n, L, 3): its values, its
gradients turned into the base frame, its own joints' columns, the arm joints' columns through the
hand's motion, and zeros elsewhere, every element once. The torch path it replaces wrote a zeroed
(n, L, m) array, then each part's blocks, each through temporaries: at B = 4,096 near the hand
that glue cost about as much as the arm's values (docs/bench/composite). The same library holds
the other compiled passes around the networks: the hand's frames, the points in each chain's
frame, the far field's spheres (``rndf.far_field``) and a network held to its box
(``box_project``, ``box_bound``: ``rndf.bounded``, about 10 % of a finger network's own time
in torch ops before). Float32 CPU tensors only; ``CompositeModel`` keeps the torch path for
the others (float64, CUDA) and where no C compiler is found. Built on first use like the native
kernel (``rndf.native.compile_shared``).
"""

from __future__ import annotations

import ctypes
import logging
import threading
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from rndf.kinematics import Walk
from rndf.native import NativeUnavailable, compile_shared, native_cache, native_enabled

__all__ = ["MAX_WALK", "CompositeGlue", "HandWalk", "SphereTable", "composite_glue", "contiguous"]

logger = logging.getLogger(__name__)

_ABI = 6  # composite_glue.c's RNDF_GLUE_ABI
_SOURCE = Path(__file__).with_name("csrc") / "composite_glue.c"
_FLAGS = ["-O3", "-march=native", "-std=gnu11", "-ffp-contract=off", "-fPIC", "-shared", "-lm"]
MAX_WALK = 64  # joints on a walk, and links of a far field (composite_glue.c's arrays)
_P = ctypes.c_void_p

_lock = threading.Lock()
_glue: CompositeGlue | None = None
_failure: str | None = None


def _pointer(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def contiguous(t: Tensor | None) -> Tensor | None:
    """``t.contiguous()``, None for None: what the compiled passes take of an optional output."""
    return None if t is None else t.contiguous()


class CompositeGlue:
    """The loaded library. ``part`` checks what it is given (dtype, device, shapes, layout) and
    raises ValueError where the compiled pass cannot take it."""

    def __init__(self, lib: ctypes.CDLL) -> None:
        lib.rndf_glue_part.restype = None
        lib.rndf_glue_part.argtypes = [ctypes.c_long, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                                       ctypes.c_int, ctypes.c_int, _P, _P, _P, _P, ctypes.c_long, _P,
                                       ctypes.c_int, _P, _P, _P]
        lib.rndf_glue_frames.restype = None
        lib.rndf_glue_frames.argtypes = [ctypes.c_long, _P, ctypes.c_long, ctypes.c_int, _P, _P, _P, _P, _P,
                                         ctypes.c_int, _P, ctypes.c_int, _P, _P, _P]
        lib.rndf_glue_spheres.restype = None
        lib.rndf_glue_spheres.argtypes = [ctypes.c_long, _P, ctypes.c_long, _P, ctypes.c_int, _P, _P, _P,
                                          _P, ctypes.c_int, _P, _P, ctypes.c_int, _P, _P, _P, ctypes.c_int,
                                          _P, _P, _P]
        lib.rndf_box_project.restype = ctypes.c_long
        lib.rndf_box_project.argtypes = [ctypes.c_long, _P, _P, _P, ctypes.c_float, _P, _P, _P, _P]
        lib.rndf_box_bound.restype = None
        lib.rndf_box_bound.argtypes = [ctypes.c_long, _P, ctypes.c_int, ctypes.c_int, _P, _P, _P,
                                       ctypes.c_float, _P, _P, _P, _P, _P, _P]
        lib.rndf_glue_into.restype = None
        lib.rndf_glue_into.argtypes = [ctypes.c_long, _P, ctypes.c_int, _P, ctypes.c_long, ctypes.c_long, _P]
        self._lib = lib

    def into(self, frames: Tensor, p: Tensor) -> Tensor:
        """p (n, 3) in the base frame seen from each frame of frames (c, n, 4, 4) (rows may be one
        frame broadcast: stride 0) -> (c, n, 3), R^T (p - t), float32 CPU."""
        n = p.shape[0]
        if (not self.takes(frames, p) or p.shape != (n, 3) or not p.is_contiguous() or frames.ndim != 4
                or frames.shape[1:] != (n, 4, 4) or frames.stride()[2:] != (4, 1)
                or (n > 1 and frames.stride(1) not in (0, 16))):
            raise ValueError(f"frames (c, n, 4, 4) and p (n, 3) float32 CPU, got {tuple(frames.shape)} "
                             f"{tuple(p.shape)}")
        points = torch.empty((frames.shape[0], n, 3))
        frame_stride = frames.stride(1) if n > 1 else 0
        self._lib.rndf_glue_into(n, p.data_ptr(), frames.shape[0], frames.data_ptr(), frames.stride(0),
                                 frame_stride, points.data_ptr())
        return points

    def box_project(self, p: Tensor, lower: np.ndarray, upper: np.ndarray,
                    band: float) -> tuple[Tensor, Tensor, Tensor, int]:
        """p (n, 3) float32 CPU, contiguous; lower, upper (3,) float32 -> c (n, 3) p clamped to the
        box, a (n,) = |p - c|, rows (R,) int64 the rows beyond the box (c != p, a NaN among them),
        and how many of those lie at a >= band (0 for band <= 0): ``rndf.domain.Domain.project``
        and ``rndf.bounded``'s regions in one pass."""
        n = p.shape[0]
        if not self.takes(p) or p.shape != (n, 3) or not p.is_contiguous():
            raise ValueError(f"p must be (n, 3) contiguous float32 on the CPU, got {tuple(p.shape)}")
        c, a = torch.empty((n, 3)), torch.empty(n)
        rows = torch.empty(n, dtype=torch.int64)
        beyond = ctypes.c_long(0)
        count = self._lib.rndf_box_project(n, p.data_ptr(), lower.ctypes.data, upper.ctypes.data, band,
                                           c.data_ptr(), a.data_ptr(), rows.data_ptr(), ctypes.byref(beyond))
        return c, a, rows[:count], int(beyond.value)

    def box_bound(self, rows: Tensor, p: Tensor, c: Tensor, a: Tensor, band: float, d: Tensor,
                  dd_dq: Tensor | None, dd_dp: Tensor | None,
                  spheres: tuple[Tensor, Tensor | None, Tensor | None] | None) -> None:
        """In place on the rows beyond the box (``box_project``'s): d (n, L), dd_dq (n, L, m) |
        None, dd_dp (n, L, 3) | None, the network's answer at c, become the box bound at p, and
        with ``spheres`` (d (R, L), dd_dq (R, L, m) where dd_dq, dd_dx (R, L, 3) where dd_dp, on
        those rows) the spheres' answer beyond the band and the blend within it:
        ``rndf.bounded.BoundedNetwork``'s arithmetic."""
        n, n_links = d.shape
        m = 0 if dd_dq is None else dd_dq.shape[2]
        s_d, s_dq, s_dx = spheres if spheres is not None else (None, None, None)
        tensors = (rows, p, c, a, d, dd_dq, dd_dp, s_d, s_dq, s_dx)
        if not all(t is None or (t.device.type == "cpu" and t.is_contiguous()) for t in tensors):
            raise ValueError("the compiled box bound takes contiguous CPU tensors")
        if not self.takes(p, c, a, d, dd_dq, dd_dp, s_d, s_dq, s_dx) or rows.dtype != torch.int64:
            raise ValueError("the compiled box bound takes float32 tensors and int64 rows")
        r = rows.shape[0]
        if r and (int(rows.min()) < 0 or int(rows.max()) >= n):
            raise ValueError(f"rows beyond the {n} rows given")
        if (p.shape != (n, 3) or c.shape != (n, 3) or a.shape != (n,)
                or (dd_dq is not None and dd_dq.shape != (n, n_links, m))
                or (dd_dp is not None and dd_dp.shape != (n, n_links, 3))):
            raise ValueError("p, c, a and the outputs must share their rows")
        if s_d is not None and (s_d.shape != (r, n_links) or (dd_dq is not None and (
                s_dq is None or s_dq.shape != (r, n_links, m))) or (dd_dp is not None and (
                s_dx is None or s_dx.shape != (r, n_links, 3)))):
            raise ValueError("the spheres' answer must cover the rows beyond the box and the outputs asked")
        self._lib.rndf_box_bound(r, rows.data_ptr(), n_links, m, p.data_ptr(), c.data_ptr(), a.data_ptr(),
                                 band, d.data_ptr(), _pointer(dd_dq), _pointer(dd_dp), _pointer(s_d),
                                 _pointer(s_dq), _pointer(s_dx))

    def spheres(self, table: SphereTable, q: Tensor, x: Tensor, *, direction: bool,
                wrt_q: bool) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """q (R, m) (rows may be one configuration broadcast: stride 0), x (R, 3), float32 CPU ->
        the distance to each link's sphere union (R, L), with ``direction`` the nearest sphere's
        unit direction (R, L, 3) (dd/dx), with ``wrt_q`` dd/dq (R, L, m):
        ``rndf.far_field.SphereFarField``'s answer."""
        rows = x.shape[0]
        if q.ndim == 2 and rows > 1 and table.n_joints and q.stride(1) != 1:
            q = q.contiguous()  # the walk reads a row's joints side by side
        if (not self.takes(q, x) or q.ndim != 2 or q.shape != (rows, table.n_joints) or x.shape != (rows, 3)
                or (table.n_joints and q.stride(1) != 1) or not x.is_contiguous()):
            raise ValueError(f"q (R, {table.n_joints}) and x (R, 3) float32 CPU, got {tuple(q.shape)} "
                             f"{tuple(x.shape)}")
        gap = torch.empty((rows, table.n_links))
        dd_dx = torch.empty((rows, table.n_links, 3)) if direction or wrt_q else None
        dd_dq = torch.empty((rows, table.n_links, table.n_joints)) if wrt_q else None
        q_stride = q.stride(0) if rows > 1 else 0
        self._lib.rndf_glue_spheres(
            rows, q.data_ptr() if table.n_joints else None, q_stride, x.data_ptr(), table.n_steps,
            table.constants.ctypes.data, table.parents.ctypes.data, table.columns.ctypes.data,
            table.prismatic.ctypes.data, table.n_links, table.after.ctypes.data,
            table.link_constants.ctypes.data,
            table.n_spheres, table.centers.ctypes.data, table.radii.ctypes.data, table.ancestors.ctypes.data,
            table.n_joints, gap.data_ptr(), _pointer(dd_dx), _pointer(dd_dq))
        return gap, dd_dx if direction else None, dd_dq

    def frames(self, walk: HandWalk, q: Tensor, *,
               with_jacobian: bool) -> tuple[Tensor, Tensor, Tensor | None]:
        """q (n, m_a) float32 CPU (rows may be apart by any stride, inner stride 1) -> the hand
        frame's pose (n, 4, 4), every chain's frame (chains, n, 4, 4), and with_jacobian the hand
        origin's geometric Jacobian (n, 6, m_a): what ``rndf.kinematics`` and
        ``CompositeModel._chain_frames`` compute in torch."""
        if q.ndim == 2 and q.shape[0] > 1 and q.stride(1) != 1:
            q = q.contiguous()  # the walk reads a row's joints side by side
        if not self.takes(q) or q.ndim != 2 or q.shape[1] != walk.n_joints:
            raise ValueError(f"q must be (n, {walk.n_joints}) float32 on the CPU, got {tuple(q.shape)} "
                             f"{q.dtype}")
        n = q.shape[0]
        hand = torch.empty((n, 4, 4))
        frames = torch.empty((walk.n_mounts, n, 4, 4))
        jacobian = torch.empty((n, 6, walk.n_joints)) if with_jacobian else None
        self._lib.rndf_glue_frames(
            n, q.data_ptr(), q.stride(0), walk.n_steps, walk.constants.ctypes.data, walk.columns.ctypes.data,
            walk.prismatic.ctypes.data, walk.tail.ctypes.data, walk.hand.ctypes.data, walk.n_mounts,
            walk.mounts.ctypes.data, walk.n_joints, hand.data_ptr(), frames.data_ptr(), _pointer(jacobian))
        return hand, frames, jacobian

    @staticmethod
    def takes(*tensors: Tensor | None) -> bool:
        """Whether these tensors are float32 on the CPU (the compiled pass's only dtype)."""
        return all(t is None or (t.dtype == torch.float32 and t.device.type == "cpu" and not t.requires_grad)
                   for t in tensors)

    def part(self, d_c: Tensor, dq_c: Tensor | None, dp_c: Tensor | None, *, link0: int, joint0: int,
             d: Tensor, dd_dq: Tensor | None, dd_dp: Tensor | None, pose: Tensor | None = None,
             moving: Tensor | None = None) -> None:
        """Write one part's rows: d_c (n, l_c), dq_c (n, l_c, m_c) | None, dp_c (n, l_c, 3) | None
        (the part's frame) into d (n, L), dd_dq (n, L, m) | None, dd_dp (n, L, 3) | None at links
        link0.., joints joint0..; pose (n, 4, 4) the part's frame in the base frame (rows may be
        one pose broadcast: stride 0), None for the base frame; moving (n, 3, m_a) | None the arm
        joints' columns' velocities (``rndf.composite._hand_velocity`` stacked)."""
        n, n_links = d.shape
        l_c = d_c.shape[1]
        m = 0 if dd_dq is None else dd_dq.shape[2]
        m_c = 0 if dq_c is None else dq_c.shape[2]
        m_a = 0 if moving is None else moving.shape[2]
        if not self.takes(d_c, dq_c, dp_c, d, dd_dq, dd_dp, pose, moving):
            raise ValueError("the compiled composite glue takes float32 CPU tensors only")
        if (dd_dq is None) != (dq_c is None) or (dd_dp is not None and dp_c is None):
            raise ValueError("dd_dq needs the part's dq_c (and dq_c dd_dq); dd_dp needs the part's dp_c")
        if moving is not None and (dp_c is None or pose is None or m_a > m):
            raise ValueError("moving needs dp_c, a pose and at most the composite's joints")
        contiguous = [t for t in (d_c, dq_c, dp_c, d, dd_dq, dd_dp, moving) if t is not None]
        if not all(t.is_contiguous() and t.shape[0] == n for t in contiguous):
            raise ValueError("the composite glue takes contiguous tensors of one row count")
        joints_fit = dd_dq is None or (0 <= joint0 and joint0 + m_c <= m)
        if not (0 <= link0 and link0 + l_c <= n_links and joints_fit):
            raise ValueError(f"links {link0}..{link0 + l_c} or joints {joint0}..{joint0 + m_c} beyond the "
                             f"composite's {n_links} links and {m} joints")
        pose_stride = 0
        if pose is not None:
            if pose.shape != (n, 4, 4) or pose.stride()[1:] != (4, 1) or pose.stride(0) not in (0, 16):
                raise ValueError(f"pose must be (n, 4, 4) row-major, rows 16 or 0 floats apart, got "
                                 f"{tuple(pose.shape)} strides {pose.stride()}")
            pose_stride = pose.stride(0)
        self._lib.rndf_glue_part(n, n_links, m, link0, l_c, joint0, m_c, _pointer(d_c), _pointer(dq_c),
                                 _pointer(dp_c), _pointer(pose), pose_stride, _pointer(moving), m_a,
                                 _pointer(d), _pointer(dd_dq), _pointer(dd_dp))


class HandWalk:
    """The arm's walk to its mount link, the hand mount and the chains' mounts, as the compiled
    frames pass reads them (float64, C order)."""

    def __init__(self, walk: tuple[Tensor, tuple[int, ...], tuple[bool, ...], Tensor], n_joints: int,
                 hand_mount: np.ndarray, mounts: list[np.ndarray]) -> None:
        constants, columns, prismatic, tail = walk
        if len(columns) > MAX_WALK:
            raise ValueError(f"the compiled frames take at most {MAX_WALK} joints to the mount, "
                             f"got {len(columns)}")
        self.n_steps, self.n_joints, self.n_mounts = len(columns), n_joints, len(mounts)
        self.constants = np.ascontiguousarray(constants.numpy(), dtype=np.float64).reshape(-1, 16)
        self.columns = np.asarray(columns, dtype=np.int32)
        self.prismatic = np.asarray(prismatic, dtype=np.int32)
        self.tail = np.ascontiguousarray(tail.numpy(), dtype=np.float64)
        self.hand = np.ascontiguousarray(hand_mount, dtype=np.float64)
        self.mounts = np.ascontiguousarray(np.stack(mounts) if mounts else np.zeros((0, 4, 4)),
                                           dtype=np.float64)
        if self.columns.size and (self.columns.min() < 0 or self.columns.max() >= n_joints):
            raise ValueError(f"walk columns {self.columns.tolist()} beyond the arm's {n_joints} joints")


class SphereTable:
    """A chain's walk and its links' bounding spheres as the compiled far field reads them
    (float64 and int32, C order): ``rndf.far_field.SphereFarField`` builds one."""

    def __init__(self, walk: Walk, n_joints: int, ancestors: Tensor, centers: np.ndarray,
                 radii: np.ndarray) -> None:
        constants, parents, columns, prismatic, after, link_constants = walk
        if len(columns) > MAX_WALK:
            raise ValueError(f"the compiled far field takes at most {MAX_WALK} joints, got {len(columns)}")
        self.n_steps, self.n_joints, self.n_links = len(columns), n_joints, len(after)
        self.n_spheres = int(radii.shape[1])
        self.constants = np.ascontiguousarray(constants.numpy(), dtype=np.float64).reshape(-1, 16)
        self.parents = np.asarray(parents, dtype=np.int32)
        self.columns = np.asarray(columns, dtype=np.int32)
        self.prismatic = np.asarray(prismatic, dtype=np.int32)
        self.after = np.asarray(after, dtype=np.int32)
        self.link_constants = np.ascontiguousarray(link_constants.numpy(), dtype=np.float64).reshape(-1, 16)
        self.centers = np.ascontiguousarray(centers, dtype=np.float64)  # (L, S, 3)
        self.radii = np.ascontiguousarray(radii, dtype=np.float64)  # (L, S)
        self.ancestors = np.ascontiguousarray(ancestors.cpu().numpy(), dtype=np.uint8)  # (L, m)
        if (self.centers.shape != (self.n_links, self.n_spheres, 3)
                or self.ancestors.shape != (self.n_links, n_joints)):
            raise ValueError("spheres or ancestors do not fit the walk's links")


def composite_glue() -> CompositeGlue | None:
    """The compiled glue, built on the first call; None where it cannot be (why is logged once)."""
    global _glue, _failure
    with _lock:
        if _glue is not None or _failure is not None:
            return _glue
        try:
            if not native_enabled():
                raise NativeUnavailable("native code is turned off (RNDF_NATIVE=0)")
            lib = compile_shared("composite_glue", (_SOURCE,), native_cache(), _FLAGS)
            lib.rndf_glue_abi.restype = ctypes.c_int
            if lib.rndf_glue_abi() != _ABI:
                raise NativeUnavailable(f"{lib._name} reports ABI {lib.rndf_glue_abi()}, rndf.composite_glue "
                                        f"expects {_ABI}")
            _glue = CompositeGlue(lib)
        except NativeUnavailable as exc:
            _failure = str(exc)
            logger.info("compiled composite glue unavailable, the torch path serves: %s", exc)
        return _glue
