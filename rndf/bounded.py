"""A network's answers held to the box it was trained in: ``BoundedNetwork``.

Inside its trained box (``rndf.domain``) a network answers for itself. Beyond it the network
would extrapolate, so a row there is answered by

- the box bound (``Domain.extend``): from the network's value at the row's projection c onto
  the box and the distance a = |p - c| to it, a lower bound of the truth;
- where the checkpoint records its links' bounding spheres (``rndf.far_field``), the
  spheres' bound, blended in from the box bound over the first ``BAND_M`` beyond the box
  (C1, still a lower bound); rows beyond that band need no network pass at all.

One implementation for every caller: the server's compute layer wraps a plain model in it,
and each part of a composite (``rndf.composite``) is one. It has the evaluator methods of
``rndf.fast`` (``distance``, ``distance_and_jacobian``, ``min_distance_and_gradient``), so
anything that takes an evaluator (``rndf.smooth_min``) takes it. For float32 on the CPU, the
regions and the bound of the common case (most rows within the band of the box) are two
compiled passes (``rndf.composite_glue``), the torch code's arithmetic in its order.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from rndf.checkpoint import Checkpoint
from rndf.composite_glue import CompositeGlue, composite_glue, contiguous
from rndf.domain import Domain
from rndf.far_field import BAND_M, SphereFarField, blend_weight
from rndf.fast import EagerEvaluator, FastRNDF
from rndf.kinematics import KinematicTree
from rndf.networks import DistanceJacobian, MinDistanceGradient

__all__ = ["BoundedNetwork", "far_field_of"]


class _Spheres(NamedTuple):
    """The far field on some rows: d (R, L), dd_dq (R, L, m) | None, dd_dx (R, L, 3) | None."""

    d: Tensor
    dd_dq: Tensor | None
    dd_dx: Tensor | None

    def rows(self, index: Tensor) -> _Spheres:
        """These rows (an index or a mask) of each."""
        return _Spheres(self.d[index], None if self.dd_dq is None else self.dd_dq[index],
                        None if self.dd_dx is None else self.dd_dx[index])


def _put(targets: tuple[Tensor, Tensor | None, Tensor | None], rows: Tensor,
         values: tuple[Tensor, Tensor | None, Tensor | None]) -> None:
    """targets[i][rows] = values[i] for d, dd_dq, dd_dp (each derivative where asked)."""
    for target, value in zip(targets, values, strict=True):
        if target is not None:
            assert value is not None
            target[rows] = value


class _Regions(NamedTuple):
    """Where each row lies against the box: c (K, 3) p projected on it, outside (K,) bool,
    a (K,) the distance to it (0 inside), network (K,) bool the rows that need the network
    (inside the box, or within the far field's band beyond it); without a far field a and
    network are None (every row needs the network, at c)."""

    c: Tensor
    outside: Tensor
    a: Tensor | None
    network: Tensor | None


def far_field_of(checkpoint: Checkpoint, *, dtype: torch.dtype = torch.float32,
                 device: torch.device | str = "cpu") -> SphereFarField | None:
    """The far field of a checkpoint's recorded bounding spheres; None where it records none,
    or no trained box (then rows beyond the box keep the box bound, or there is no box).
    Raises ValueError where the spheres do not fit the robot (a link without spheres)."""
    if checkpoint.link_bounds is None or checkpoint.domain is None:
        return None
    robot = checkpoint.robot
    tree = KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, robot.link_names)
    return SphereFarField(tree, checkpoint.link_bounds, dtype=dtype, device=device)


class BoundedNetwork:
    """``impl`` (a network's evaluator) answering only inside ``domain`` (None: everywhere),
    beyond it the box bound, going over to ``far_field``'s spheres (None: the box bound
    throughout). Shapes as ``rndf.fast``: q (K, m), p (K, 3) in the network's frame."""

    def __init__(self, impl: FastRNDF | EagerEvaluator, domain: Domain | None,
                 far_field: SphereFarField | None = None) -> None:
        if far_field is not None and domain is None:
            raise ValueError("a far field needs the trained box it starts from")
        self.impl = impl
        self.domain = domain
        self.far_field = far_field
        # float32 on the CPU: the regions and the bound by two compiled passes (rndf.composite_glue)
        # where they build, the same arithmetic as the torch code below (used otherwise, and with
        # compiled False)
        self.compiled = True

    def _regions(self, p: Tensor) -> _Regions | None:
        """None where there is no box or every row is inside it."""
        if self.domain is None:
            return None
        c, outside = self.domain.project(p)
        if not bool(outside.any()):
            return None
        if self.far_field is None:  # the box bound needs c alone
            return _Regions(c, outside, None, None)
        gap = p - c
        a = torch.sqrt(gap[:, 0] * gap[:, 0] + gap[:, 1] * gap[:, 1] + gap[:, 2] * gap[:, 2])  # (K,)
        return _Regions(c, outside, a, a < BAND_M)

    def _network(self, q: Tensor, p: Tensor, wrt_q: bool, wrt_p: bool) -> DistanceJacobian:
        if not (wrt_q or wrt_p):
            return DistanceJacobian(self.impl.distance(q, p), None, None)
        return self.impl.distance_and_jacobian(q, p, wrt_q=wrt_q, wrt_p=wrt_p)

    # ---------------------------------------------------------------- every link
    def distance(self, q: Tensor, p: Tensor) -> Tensor:
        """q (K, m), p (K, 3) -> d (K, L)."""
        return self.distance_and_jacobian(q, p, wrt_q=False, wrt_p=False).d

    def _spheres(self, q: Tensor, p: Tensor, wrt_q: bool, wrt_p: bool) -> _Spheres:
        """The far field's answer on these rows: d (R, L), dd_dq (R, L, m) and dd_dx (R, L, 3)
        where asked (the values alone skip the nearest spheres' directions)."""
        assert self.far_field is not None
        if not (wrt_q or wrt_p):
            return _Spheres(self.far_field.distance(q, p), None, None)
        out = self.far_field.distance_and_derivatives(q, p, wrt_q=wrt_q)
        return _Spheres(out.d, out.dd_dq, out.dd_dx if wrt_p else None)

    def _compiled_answer(self, q: Tensor, p: Tensor, wrt_q: bool, wrt_p: bool) -> DistanceJacobian | None:
        """``distance_and_jacobian`` by the compiled passes where they serve (float32 CPU, a box,
        most rows within the band of it: the network on every row at its projection, the spheres
        on the rows beyond the box); None where the torch code must answer."""
        if self.domain is None or not self.compiled or not CompositeGlue.takes(q, p):
            return None
        glue = composite_glue()
        if glue is None:
            return None
        band = BAND_M if self.far_field is not None else 0.0
        p = p.contiguous()
        c, a, rows, beyond = glue.box_project(p, *self.domain.bound_arrays(torch.float32), band)
        if rows.numel() == 0:
            return self._network(q, p, wrt_q, wrt_p)
        n = p.shape[0]
        if self.far_field is not None and 2 * (n - beyond) <= n:
            return None  # mostly beyond the band: the torch code runs the network on the near rows only
        at_c = self._network(q, c, wrt_q, wrt_p)
        d, dd_dq, dd_dp = at_c.d.contiguous(), contiguous(at_c.dd_dq), contiguous(at_c.dd_dp)
        spheres = None
        if self.far_field is not None:  # this call's own outputs: the bound goes into them
            s = self._spheres(q[rows], p[rows], wrt_q, wrt_p)
            spheres = (s.d.contiguous(), contiguous(s.dd_dq), contiguous(s.dd_dx))
        glue.box_bound(rows, p, c, a, band, d, dd_dq, dd_dp, spheres)
        return DistanceJacobian(d, dd_dq, dd_dp)

    def distance_and_jacobian(self, q: Tensor, p: Tensor, *, wrt_q: bool = True,
                              wrt_p: bool = False) -> DistanceJacobian:
        """q (K, m), p (K, 3) -> d (K, L), dd_dq (K, L, m) | None, dd_dp (K, L, 3) | None."""
        compiled = self._compiled_answer(q, p, wrt_q, wrt_p)
        if compiled is not None:
            return compiled
        regions = self._regions(p)
        if regions is None:
            return self._network(q, p, wrt_q, wrt_p)
        c, outside, a, network = regions
        assert self.domain is not None
        if self.far_field is None:
            return DistanceJacobian(*self.domain.extend(p, c, outside, *self._network(q, c, wrt_q, wrt_p),
                                                        in_place=True))
        assert a is not None and network is not None
        near = network.nonzero().squeeze(1)
        if 2 * near.numel() <= p.shape[0]:  # mostly beyond the band: the spheres on every row, then the rest
            d, dd_dq, dd_dp = self._spheres(q, p, wrt_q, wrt_p)
            if near.numel() == 0:
                return DistanceJacobian(d, dd_dq, dd_dp)
            band = (network & outside).nonzero().squeeze(1)
            in_band = _Spheres(d, dd_dq, dd_dp).rows(band)
            # inside the box, or in the band: the network at c, the box bound beyond the box
            at_c = self._network(q[near], c[near], wrt_q, wrt_p)
            _put((d, dd_dq, dd_dp), near,
                 self.domain.extend(p[near], c[near], outside[near], *at_c, in_place=True))
        else:  # mostly near: the network on every row at c (no gathers), one sphere pass beyond the box
            # the network's outputs are this call's own: the bound goes into them
            d, dd_dq, dd_dp = self.domain.extend(p, c, outside, *self._network(q, c, wrt_q, wrt_p),
                                                 in_place=True)
            rows = outside.nonzero().squeeze(1)  # beyond the box: in the band and beyond it
            spheres = self._spheres(q[rows], p[rows], wrt_q, wrt_p)
            beyond = ~network[rows]  # (R,): beyond the band, the spheres' bound alone
            _put((d, dd_dq, dd_dp), rows[beyond], spheres.rows(beyond))
            band, in_band = rows[~beyond], spheres.rows(~beyond)
        if band.numel() == 0:
            return DistanceJacobian(d, dd_dq, dd_dp)
        # in the band: (1 - w) e + w s, e the box bound (in d now), s the spheres'
        w, dw_da = blend_weight(a[band], BAND_M)  # (R,)
        bound = d[band]  # (R, L)
        d[band] = bound + w[:, None] * (in_band.d - bound)
        if dd_dq is not None:
            assert in_band.dd_dq is not None
            dd_dq[band] = dd_dq[band] + w[:, None, None] * (in_band.dd_dq - dd_dq[band])
        if dd_dp is not None:
            assert in_band.dd_dx is not None
            along = (p[band] - c[band]) / a[band, None]  # (R, 3): d a / d p
            slope = (in_band.d - bound) * dw_da[:, None]  # (R, L): (s - e) w'(a)
            dd_dp[band] = (dd_dp[band] + w[:, None, None] * (in_band.dd_dx - dd_dp[band])
                           + slope[:, :, None] * along[:, None, :])
        return DistanceJacobian(d, dd_dq, dd_dp)

    # ---------------------------------------------------------------- one link per row
    def min_distance_and_gradient(self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False,
                                  link: Tensor | None = None) -> MinDistanceGradient:
        """q (K, m), p (K, 3) -> every link's distance d (K, L), one link per row (K,) (the
        closest of the bounded distances, the first minimum, unless ``link`` names it) and
        that link's derivatives dd_dq (K, m) | None, dd_dp (K, 3) | None: one seeded
        reverse pass per row that needs the network (a second one only for rows whose
        closest link beyond the box is another than at its projection), one sphere pass
        over the rows beyond the box."""
        regions = self._regions(p)
        if regions is None:
            return self.impl.min_distance_and_gradient(q, p, wrt_q=wrt_q, wrt_p=wrt_p, link=link)
        if not (wrt_q or wrt_p):
            d = self.distance(q, p)
            return MinDistanceGradient(d, d.min(dim=1).indices if link is None else link, None, None)
        assert self.domain is not None
        c, outside, a, network = regions
        n, m = p.shape[0], q.shape[1]
        # the rows that need the network: all of them (a view, no gathers) without a far field
        near: Tensor | slice = slice(None) if network is None else network.nonzero().squeeze(1)
        d = p.new_empty((n, self.impl.n_links))
        dd_dq = p.new_empty((n, m)) if wrt_q else None
        dd_dp = p.new_empty((n, 3)) if wrt_p else None
        at_c = None
        if network is None or int(network.sum()):  # every link's distance at c, one link's derivatives there
            at_c = self.impl.min_distance_and_gradient(q[near], c[near], wrt_q=wrt_q, wrt_p=wrt_p,
                                                       link=None if link is None else link[near])
            d[near] = self.domain.extend(p[near], c[near], outside[near], at_c.d)[0]
        spheres = None
        if self.far_field is not None:  # beyond the box: every link's spheres, for the rows' links
            assert a is not None and network is not None
            rows = outside.nonzero().squeeze(1)
            spheres = self._spheres(q[rows], p[rows], wrt_q, True)
            beyond = ~network[rows]  # (R,): beyond the band, the spheres alone
            far, band = rows[beyond], rows[~beyond]
            d[far] = spheres.d[beyond]
            w, dw_da = blend_weight(a[band], BAND_M)  # (R_b,)
            bound_band = d[band]  # (R_b, L): the box bound
            d[band] = bound_band + w[:, None] * (spheres.d[~beyond] - bound_band)
        chosen = d.min(dim=1).indices if link is None else link
        if at_c is not None:
            g_q, g_p = at_c.dd_dq, at_c.dd_dp
            moved = (chosen[near] != at_c.link).nonzero().squeeze(1)  # indices into near
            if moved.numel():  # the bound (or the blend) picked another link than c did
                again_rows = moved if isinstance(near, slice) else near[moved]
                again = self.impl.min_distance_and_gradient(q[again_rows], c[again_rows], wrt_q=wrt_q,
                                                            wrt_p=wrt_p, link=chosen[again_rows])
                if g_q is not None and again.dd_dq is not None:
                    g_q = g_q.index_copy(0, moved, again.dd_dq)
                if g_p is not None and again.dd_dp is not None:
                    g_p = g_p.index_copy(0, moved, again.dd_dp)
            # the box bound's chain rule on the chosen link's column: (k, 1), (k, 1, m), (k, 1, 3)
            _, e_dq, e_dp = self.domain.extend(p[near], c[near], outside[near],
                                               at_c.d.gather(1, chosen[near, None]),
                                               None if g_q is None else g_q[:, None],
                                               None if g_p is None else g_p[:, None])
            if dd_dq is not None and e_dq is not None:
                dd_dq[near] = e_dq[:, 0]
            if dd_dp is not None and e_dp is not None:
                dd_dp[near] = e_dp[:, 0]
        if spheres is None:
            return MinDistanceGradient(d, chosen, dd_dq, dd_dp)
        # the spheres' derivatives of each row's link: (R, m), (R, 3)
        picked = chosen[rows]
        along_rows = torch.arange(rows.numel(), device=rows.device)
        s_dq = None if spheres.dd_dq is None else spheres.dd_dq[along_rows, picked]
        assert spheres.dd_dx is not None
        s_dx = spheres.dd_dx[along_rows, picked]
        if dd_dq is not None:  # beyond the band, the spheres'; in the band, blended into them
            assert s_dq is not None
            dd_dq[far] = s_dq[beyond]
            dd_dq[band] = dd_dq[band] + w[:, None] * (s_dq[~beyond] - dd_dq[band])
        if dd_dp is not None:
            assert a is not None
            dd_dp[far] = s_dx[beyond]
            along = (p[band] - c[band]) / a[band, None]  # (R_b, 3)
            s = spheres.d[~beyond].gather(1, picked[~beyond, None])[:, 0]  # (R_b,)
            e = bound_band.gather(1, picked[~beyond, None])[:, 0]  # (R_b,) the box bound of that link
            dd_dp[band] = (dd_dp[band] + w[:, None] * (s_dx[~beyond] - dd_dp[band])
                           + ((s - e) * dw_da)[:, None] * along)
        return MinDistanceGradient(d, chosen, dd_dq, dd_dp)
