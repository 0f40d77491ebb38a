"""The answer beyond a model's trained box from its links' bounding spheres.

Beyond the box its network was trained in, a model's output is an extrapolation; the box bound
of ``rndf.domain`` (sqrt(a^2 + b^2) with the network's value b at the projection onto the box,
a the distance to it) keeps the answer safe but loose: at least 1 / sqrt(2) of the truth, so
a point a metre from a finger may be answered 0.3 m too close, and it still costs a network
pass. Where the checkpoint records its links' bounding spheres (``rndf.bounds``: spheres in
each link's frame whose union holds the link's mesh), the distance to the union,

    s_l(q, x) = min_i |x - C_i(q)| - r_i,   C_i(q) = T_l(q) c_i,

is an exact lower bound of x's distance to link l (the link lies inside the union), tight to
the spheres' overshoot of the mesh (millimetres for a finger, a few centimetres for the
iiwa's base), and costs the links' forward kinematics and a few norms.

``SphereFarField`` answers a row x beyond the box (a = |x - c| > 0, c its projection) with

    d = (1 - w(a)) e + w(a) s,   w(a) = smoothstep(a / band),

e the box bound (needs the network at c), so that the answer is the box bound at the box's
faces, the spheres' bound from ``band`` metres beyond, continuous with continuous
derivatives in between, and below the truth throughout (both terms are lower bounds where
the network's value at c is). Rows beyond the band need no network pass at all. Its
derivatives, for the nearest sphere's unit direction u = (x - C) / |x - C|:

    ds/dx = u,   ds/dq_j = -u . dC/dq_j = -u . (w_j x (C - o_j))   (prismatic: -u . w_j)

for the joints that move the link (``rndf.kinematics``), and the blend's own term
(s - e) w'(a) (x - c) / a in dd/dx.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rndf.bounds import LinkBounds
from rndf.composite_glue import MAX_WALK, CompositeGlue, SphereTable, composite_glue
from rndf.kinematics import Kinematics, KinematicTree

__all__ = ["BAND_M", "SphereDistances", "SphereFarField", "blend_weight"]

BAND_M = 0.05  # metres beyond the box over which the answer goes from the box bound to the spheres'


@dataclass(frozen=True)
class SphereDistances:
    """Rows' distances to the links' sphere unions, d (R, L), their derivatives dd/dx
    (R, L, 3) and where asked dd/dq (R, L, m)."""

    d: Tensor
    dd_dq: Tensor | None
    dd_dx: Tensor


@dataclass(frozen=True)
class _Nearest:
    """Per row and link, the nearest sphere: gap (R, L) (distance minus radius) and, where
    asked, the unit direction from its centre to the point (R, L, 3), root frame; the pass's
    kinematics, walked once for all rows where ``shared``."""

    gap: Tensor
    direction: Tensor | None
    fk: Kinematics
    shared: bool
    x_rows: Tensor  # (3, R): the points, rows last


class SphereFarField:
    """A model's links' bounding spheres as functions of q and x (the model's frame).

    Written in components, rows last ((L, S, R) tensors per axis, no reductions over axes of
    3): torch's norms, crosses, small batched products and broadcasts over short inner axes
    cost several times the arithmetic on the CPU."""

    def __init__(self, tree: KinematicTree, bounds: LinkBounds, *, dtype: torch.dtype,
                 device: torch.device | str) -> None:
        missing = [name for name in tree.link_names if name not in bounds.links]
        if missing:
            raise ValueError(f"link_bounds hold no spheres for links {missing}")
        self.tree = tree.to(dtype=dtype, device=device)
        most = max(bounds.links[name].radii.shape[0] for name in tree.link_names)
        centers = torch.zeros((len(tree.link_names), most, 3), dtype=torch.float64)
        radii = torch.zeros((len(tree.link_names), most), dtype=torch.float64)
        for index, name in enumerate(tree.link_names):
            spheres = bounds.links[name]
            count = spheres.radii.shape[0]
            # pad with the link's first sphere again: the same minimum
            centers[index] = torch.as_tensor(spheres.centers[[*range(count), *[0] * (most - count)]])
            radii[index] = torch.as_tensor(spheres.radii[[*range(count), *[0] * (most - count)]])
        # (L, S, 1) per axis, link frames (rows last: broadcast along the rows)
        self._centers = [centers[:, :, i, None].to(dtype=dtype, device=device).contiguous() for i in range(3)]
        self.radii = radii.to(dtype=dtype, device=device)  # (L, S)
        # float32 on the CPU: the same answer by one compiled pass (rndf.composite_glue), where it
        # builds and the walk fits it; the torch pass below otherwise (and with compiled False)
        self.compiled = torch.device(device).type == "cpu" and dtype == torch.float32
        self._table: SphereTable | None = None
        if self.compiled and len(tree.joint_names) <= MAX_WALK and len(tree.link_names) <= MAX_WALK:
            self._table = SphereTable(tree.walk(), tree.n_joints, tree.ancestors, centers.numpy(),
                                      radii.numpy())

    def _compiled(self, q: Tensor, x: Tensor) -> tuple[CompositeGlue, SphereTable] | None:
        if not self.compiled or self._table is None or not CompositeGlue.takes(q, x):
            return None
        glue = composite_glue()
        return None if glue is None else (glue, self._table)

    @property
    def n_links(self) -> int:
        return len(self.tree.link_names)

    def _nearest(self, q: Tensor, x: Tensor, *, direction: bool) -> _Nearest:
        """Each row's nearest sphere per link. A q broadcast along its rows (stride 0: one
        configuration for a cloud) is walked once. Rows last throughout: (L, S, R) per axis."""
        rows = x.shape[0]
        shared = rows > 1 and q.stride(0) == 0
        fk = self.tree.forward(q[:1] if shared else q)
        frame = fk.columns  # (L, 4, 3, k): [l, j, i] = R_ij of link l, j = 3 its translation
        x_rows = x.T.contiguous()  # (3, R)
        offset = [x_rows[i] - frame[:, 3, i] for i in range(3)]  # per axis (L, R): x - t
        # the point in each link's frame, R^T (x - t): (R^T v)_j = sum_i R_ij v_i, per axis (L, R)
        local = [offset[0] * frame[:, j, 0] + offset[1] * frame[:, j, 1] + offset[2] * frame[:, j, 2]
                 for j in range(3)]
        to_center = [local[j][:, None, :] - self._centers[j] for j in range(3)]  # per axis (L, S, R)
        length = torch.sqrt(to_center[0] * to_center[0] + to_center[1] * to_center[1]
                            + to_center[2] * to_center[2])  # (L, S, R)
        if length.shape[1] == 1:
            gap, index = length[:, 0] - self.radii[:, :1], None  # (L, R)
        else:
            gap, index = (length - self.radii[:, :, None]).min(dim=1)  # (L, R)
        if not direction:
            return _Nearest(gap.T, None, fk, shared, x_rows)
        if index is None:
            norm, along = length[:, 0], [c[:, 0] for c in to_center]
        else:
            pick = index[:, None, :]  # (L, 1, R)
            norm = length.gather(1, pick)[:, 0]
            along = [c.gather(1, pick)[:, 0] for c in to_center]  # per axis (L, R), link frame
        norm = norm.clamp_min(torch.finfo(x.dtype).tiny)
        unit = [a / norm for a in along]
        # back to the root frame, R u: per axis (L, R), stacked (3, L, R), served as (R, L, 3)
        world = torch.stack([frame[:, 0, i] * unit[0] + frame[:, 1, i] * unit[1] + frame[:, 2, i] * unit[2]
                             for i in range(3)])
        return _Nearest(gap.T, world.permute(2, 1, 0), fk, shared, x_rows)

    def distance(self, q: Tensor, x: Tensor) -> Tensor:
        """q (R, m), x (R, 3) -> (R, L) distances to the links' sphere unions."""
        compiled = self._compiled(q, x)
        if compiled is not None:
            glue, table = compiled
            return glue.spheres(table, q, x.contiguous(), direction=False, wrt_q=False)[0]
        return self._nearest(q, x, direction=False).gap

    def distance_and_derivatives(self, q: Tensor, x: Tensor, *, wrt_q: bool) -> SphereDistances:
        """q (R, m), x (R, 3) -> d (R, L), dd/dq (R, L, m) if ``wrt_q``, dd/dx (R, L, 3)."""
        compiled = self._compiled(q, x)
        if compiled is not None:
            glue, table = compiled
            gap, dd_dx, dd_dq = glue.spheres(table, q, x.contiguous(), direction=True, wrt_q=wrt_q)
            assert dd_dx is not None
            return SphereDistances(gap, dd_dq, dd_dx)
        near = self._nearest(q, x, direction=True)
        assert near.direction is not None
        dd_dq = self._by_joints(near, x, near.direction, self.tree.ancestors[:, :, None]) if wrt_q else None
        return SphereDistances(near.gap, dd_dq, near.direction)

    def _by_joints(self, near: _Nearest, x: Tensor, direction: Tensor, moves: Tensor) -> Tensor:
        """-u . dC/dq_j for the nearest centres C and directions u (R, L', 3): (R, L', m).
        C moves with its link, and C = x - |x - C| u, so u . dC/dq_j = u . (w_j x (x - o_j)):
        the velocity at x of a point carried by the link, one (m, R) per axis for all links.
        ``moves``: (L', m, 1) or (L', m, R), the joints that move each link."""
        rows, m = x.shape[0], self.tree.n_joints
        if m == 0:
            return x.new_zeros((rows, direction.shape[1], 0))
        axes, origins = near.fk.joint_axes, near.fk.joint_origins  # (m, 3, k)
        r = [near.x_rows[i] - origins[:, i] for i in range(3)]  # per axis (m, R)
        w = [axes[:, i] for i in range(3)]  # per axis (m, k)
        velocity = [w[1] * r[2] - w[2] * r[1], w[2] * r[0] - w[0] * r[2], w[0] * r[1] - w[1] * r[0]]
        prismatic = self.tree.prismatic[:, None]  # (m, 1)
        if bool(prismatic.any()):
            velocity = [torch.where(prismatic, w[i].expand(m, rows), velocity[i]) for i in range(3)]
        u = direction.permute(2, 1, 0)  # (3, L', R)
        # (L', m, R): -sum_i u_i v_i
        by_joint = -(u[0][:, None] * velocity[0] + u[1][:, None] * velocity[1] + u[2][:, None] * velocity[2])
        masked: Tensor = (by_joint * moves.to(x.dtype)).permute(2, 0, 1)  # (R, L', m)
        return masked


def blend_weight(a: Tensor, band: float) -> tuple[Tensor, Tensor]:
    """smoothstep(a / band) and its derivative by a: w = 3 t^2 - 2 t^3, t = clamp(a / band, 0, 1)."""
    t = (a / band).clamp(0.0, 1.0)
    return t * t * (3 - 2 * t), 6 * t * (1 - t) / band
