"""What the server computes, in pure torch: no gRPC, no threads.

Every query is a *work* object over a flat range of samples, one sample being one
(configuration, point) pair that the network evaluates in one row:

- ``DistanceWork`` paired: q (B, m), points (B, 3) -> B samples, sample b = (q[b], p[b]).
- ``DistanceWork`` cloud: q (B, m), points (N, 3) -> B * N samples, sample b * N + n =
  (q[b], p[n]). q is expanded per point only for the samples of one pass, never for the
  whole (B, N) grid.
- ``CollisionWork``: like cloud, but each pass is reduced at once to running minima per
  configuration, so no (B, N, L) array ever exists.

A work object hands out its inputs for any sample range (``inputs``), takes the network's
outputs for that range back (``accept``) and, once every sample is accepted, gives its
result as numpy arrays (``result``). The batcher concatenates ranges of several works of
one ``Kind`` into one forward pass; ``run`` does the same for a single work in-process.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, TypeVar

import numpy as np
import torch
from torch import Tensor

from rndf.bounded import BoundedNetwork
from rndf.composite import CompositeModel
from rndf.domain import Domain
from rndf.far_field import SphereFarField
from rndf.fast import EagerEvaluator, FastRNDF, fast_evaluator
from rndf.networks import DistanceNetwork
from rndf.smooth_min import smooth_from_distances, smooth_min_distance_and_gradient
from rndf_server.errors import NonFiniteOutput

__all__ = [
    "COMPUTE_PATHS",
    "ClosestOutputs",
    "CollisionResult",
    "CollisionWork",
    "DistanceResult",
    "DistanceWork",
    "Evaluator",
    "Kind",
    "Outputs",
    "run",
]


class Kind(NamedTuple):
    """Which derivatives a forward pass computes; works of one kind share passes."""

    wrt_q: bool = False  # dd/dq (K, L, m)
    wrt_p: bool = False  # dd/dp (K, L, 3)
    # the derivatives of each sample's closest link only: dd/dq (K, m), dd/dp (K, 3), from
    # one reverse pass seeded at that link (min_over_links with derivatives)
    closest_only: bool = False
    # with closest_only: the smooth minimum's derivatives at this temperature (metres; 0: the
    # hard minimum's), one seeded pass per rank of weighted link (rndf.smooth_min)
    smooth_temperature: float = 0.0


_Outputs = TypeVar("_Outputs", "Outputs", "ClosestOutputs", "SmoothOutputs")


class Outputs(NamedTuple):
    """One pass's outputs for K samples: d (K, L), dd_dq (K, L, m) | None, dd_dp (K, L, 3) | None."""

    d: Tensor
    dd_dq: Tensor | None
    dd_dp: Tensor | None

    def rows(self, start: int, stop: int) -> Outputs:
        """Rows [start, stop) of every output."""
        return _rows(self, start, stop)


class ClosestOutputs(NamedTuple):
    """A ``closest_only`` pass's outputs for K samples: d (K, L) every link's distance, link
    (K,) int64 each sample's closest link (the first minimum of its row of d), and that
    link's dd_dq (K, m) | None and dd_dp (K, 3) | None."""

    d: Tensor
    link: Tensor
    dd_dq: Tensor | None
    dd_dp: Tensor | None

    def rows(self, start: int, stop: int) -> ClosestOutputs:
        """Rows [start, stop) of every output."""
        return _rows(self, start, stop)


class SmoothOutputs(NamedTuple):
    """A smooth-minimum pass's outputs for K samples: d (K, L) every link's distance, d_smooth
    (K,) the smooth minimum, link (K,) int64 the hard minimum's link, and the smooth minimum's
    dd_dq (K, m) | None and dd_dp (K, 3) | None."""

    d: Tensor
    d_smooth: Tensor
    link: Tensor
    dd_dq: Tensor | None
    dd_dp: Tensor | None

    def rows(self, start: int, stop: int) -> SmoothOutputs:
        """Rows [start, stop) of every output."""
        return _rows(self, start, stop)


PassOutputs = Outputs | ClosestOutputs | SmoothOutputs


def _rows(outputs: _Outputs, start: int, stop: int) -> _Outputs:
    """Rows [start, stop) of every output of a pass (None stays None)."""
    return type(outputs)(*(None if t is None else t[start:stop] for t in outputs))


def _numpy(t: Tensor) -> np.ndarray:
    """A CPU tensor's numpy view (no copy), else a copy to the host."""
    if t.requires_grad:
        t = t.detach()
    return t.numpy() if t.device.type == "cpu" else t.cpu().numpy()


COMPUTE_PATHS = ("fast", "eager")


class Evaluator:
    """A network with its chunk sizes: ``evaluator(kind, q (K, m), p (K, 3)) -> Outputs``.

    ``compute_path`` "fast" (the default) evaluates RNDF networks with ``rndf.fast.FastRNDF``
    (values by the compiled C kernel of ``rndf.native`` where it builds, float32 on CPU,
    else stacked heads in torch; hand-written reverse pass for the derivatives; same answers as the
    eager network within float32 rounding; on CPU its chunks run on ``workers`` threads,
    0 = as many as torch has intra-op threads when the evaluator is built) and the
    baselines eagerly; "eager" evaluates every network eagerly: values under
    ``torch.inference_mode``, derivatives through ``rndf.networks.distance_and_jacobian``
    (one forward, L reverse passes). A ``closest_only`` kind (min_over_links with
    derivatives) takes each sample's closest link's derivatives alone, from one reverse pass
    seeded at that link (``min_distance_and_gradient`` of either path).
    Chunk sizes: rows per network call for values (``chunk_samples``) and for derivatives
    (``jacobian_chunk_samples``); 0 picks the defaults for the path and the device
    (``rndf.fast``'s defaults for each path).
    ``domain`` (the checkpoint's, ``rndf.domain``) and ``far_field`` (its links' bounding
    spheres, ``rndf.bounded.far_field_of``): points outside the box the model was trained in
    get the box bound from the network at their projection on the box, going over to the
    spheres' bound beyond it, never the network's extrapolation (``rndf.bounded``); a domain
    of None (a checkpoint without one) evaluates every point. A composite holds each of its
    parts to its own box (``rndf.composite``), so its ``domain`` (the system's box) only counts.
    ``on_beyond_box(n)`` is told how many samples of a pass were beyond it (metrics).
    Every pass's outputs are checked: a non-finite value anywhere (a corrupt or diverged
    model) fails the whole pass with ``NonFiniteOutput`` (INTERNAL) instead of an answer, so
    that a NaN can never read as "free"; ``on_nonfinite(n)`` is told how many samples had one.
    """

    def __init__(
        self,
        network: DistanceNetwork | CompositeModel,
        *,
        chunk_samples: int = 0,
        jacobian_chunk_samples: int = 0,
        compute_path: str = "fast",
        workers: int = 0,
        domain: Domain | None = None,
        far_field: SphereFarField | None = None,
        on_beyond_box: Callable[[int], None] | None = None,
        on_nonfinite: Callable[[int], None] | None = None,
    ) -> None:
        if compute_path not in COMPUTE_PATHS:
            raise ValueError(f"compute_path must be one of {COMPUTE_PATHS}, got {compute_path!r}")
        self.network = network
        self.domain = domain
        self.on_beyond_box = on_beyond_box
        self.on_nonfinite = on_nonfinite
        chunks = {"chunk_samples": chunk_samples, "jacobian_chunk_samples": jacobian_chunk_samples}
        self.impl: FastRNDF | EagerEvaluator | CompositeModel
        self.bounded: BoundedNetwork | CompositeModel  # what a pass calls: the answers held to the box
        if isinstance(network, CompositeModel):
            # built with its parts' evaluators (rndf.composite.load_composite: compute path,
            # chunks and workers); each part applies its own trained box and far field
            self.device = network.device
            self.impl = self.bounded = network
            parts = {type(part.impl) for part in network.parts}
            self.compute_path = "fast" if parts <= {FastRNDF} else "eager"
        else:
            self.device = next(network.parameters()).device
            if compute_path == "fast":
                self.impl = fast_evaluator(network, **chunks, workers=workers)
            else:
                self.impl = EagerEvaluator(network, **chunks)
            self.bounded = BoundedNetwork(self.impl, domain, far_field)
            self.compute_path = "fast" if isinstance(self.impl, FastRNDF) else "eager"  # what runs
        # what computes values on the fast path: "native" (rndf.native's C kernel) or "torch"
        self.values_kernel = getattr(self.impl, "values_kernel", "torch")
        if getattr(self.impl, "uses_amx", False):
            self.values_kernel += " (AMX)"
        self.workers = getattr(self.impl, "workers", 1)  # threads running chunks side by side
        self.chunk_samples = self.impl.chunk_samples
        self.jacobian_chunk_samples = self.impl.jacobian_chunk_samples
        # torch intra-op threads for the thread that calls this evaluator: 1 where the fast
        # path runs chunks on its own workers (see Batcher), else what torch has now
        fast = isinstance(self.impl, FastRNDF) or (isinstance(self.impl, CompositeModel)
                                                   and self.compute_path == "fast")
        own_threads = fast and self.device.type == "cpu" and self.workers > 1
        self.caller_intra_op_threads = 1 if own_threads else torch.get_num_threads()

    def __call__(self, kind: Kind, q: Tensor, p: Tensor) -> PassOutputs:
        outputs: PassOutputs
        if self.domain is not None and self.on_beyond_box is not None:
            beyond = _count(self.domain.project(p)[1])
            if beyond:
                self.on_beyond_box(beyond)
        if kind.smooth_temperature > 0:
            outputs = self._smooth_outputs(kind, q, p)
        else:
            outputs = self._network_outputs(kind, q, p)
        if not _all_finite(outputs):
            bad = _nonfinite_samples(outputs)
            if self.on_nonfinite is not None:
                self.on_nonfinite(bad)
            raise NonFiniteOutput(
                f"the model computed non-finite values for {bad} of {q.shape[0]} samples; "
                "refusing to answer (the server's log names the model)"
            )
        return outputs

    def _network_outputs(self, kind: Kind, q: Tensor, p: Tensor) -> Outputs | ClosestOutputs:
        """The model's answer, held to its trained box (``rndf.bounded``)."""
        if kind.closest_only:
            closest = self.bounded.min_distance_and_gradient(q, p, wrt_q=kind.wrt_q, wrt_p=kind.wrt_p)
            return ClosestOutputs(*closest)
        if not (kind.wrt_q or kind.wrt_p):
            return Outputs(self.bounded.distance(q, p), None, None)
        return Outputs(*self.bounded.distance_and_jacobian(q, p, wrt_q=kind.wrt_q, wrt_p=kind.wrt_p))

    def _smooth_outputs(self, kind: Kind, q: Tensor, p: Tensor) -> SmoothOutputs:
        """The smooth minimum over the links' bounded distances and its gradient
        (``rndf.smooth_min``), through the bounded network's one-link passes."""
        out = smooth_min_distance_and_gradient(self.bounded, q, p, temperature=kind.smooth_temperature,
                                               wrt_q=kind.wrt_q, wrt_p=kind.wrt_p)
        return SmoothOutputs(out.d, out.d_smooth, out.d.min(dim=1).indices, out.dd_dq, out.dd_dp)


def _count(mask: Tensor) -> int:
    """True entries of a bool tensor; on the CPU through numpy, whose call costs a small
    pass a few microseconds where torch's dispatch costs several times that."""
    if mask.device.type == "cpu":
        return int(np.count_nonzero(mask.numpy()))
    return int(mask.sum())


def _all_finite(outputs: Outputs | ClosestOutputs) -> bool:
    """Whether every output value is finite: one reduction (and one device sync) per pass.
    A sum is non-finite iff some term is (NaN, +-inf) or the finite terms overflow, which
    needs values near 1e38 m: refused too, rightly. CPU outputs are summed by numpy (float32
    like torch's sum; a small pass's sum costs a quarter of torch's dispatch)."""
    floats = [t for t in _floats(outputs) if t is not None]
    if all(t.device.type == "cpu" for t in floats):
        with np.errstate(all="ignore"):  # an overflow or inf - inf is the answer here, not a warning
            return all(math.isfinite(_numpy(t).sum(dtype=np.float32)) for t in floats)
    total = sum(t.sum(dtype=torch.float32) for t in floats)
    return bool(torch.isfinite(total))


def _floats(outputs: Outputs | ClosestOutputs) -> tuple[Tensor | None, ...]:
    """The outputs that can be non-finite (a closest link is an integer)."""
    return (outputs.d, outputs.dd_dq, outputs.dd_dp)


def _nonfinite_samples(outputs: Outputs | ClosestOutputs) -> int:
    """How many rows (samples) hold a non-finite value in any output (the failure path only)."""
    bad = torch.zeros(outputs.d.shape[0], dtype=torch.bool, device=outputs.d.device)
    for t in _floats(outputs):
        if t is not None:
            bad |= ~torch.isfinite(t).reshape(t.shape[0], -1).all(dim=1)
    return int(bad.sum())


def grid_inputs(q: Tensor, points: Tensor, start: int, stop: int) -> tuple[Tensor, Tensor]:
    """Samples [start, stop) of the (B, N) grid of every point at every configuration,
    sample b * N + n = (q[b], points[n]): q (k, m), p (k, 3) with k = stop - start.

    Slices and broadcasts, no index arithmetic: within one configuration q is one row
    broadcast and p a view of points.
    """
    n = points.shape[0]
    first, last = start // n, (stop - 1) // n + 1  # configurations [first, last) are touched
    offset, size = start - first * n, stop - start
    if last - first == 1:
        return q[first].expand(size, -1), points[offset : offset + size]
    span = last - first
    q_rows = q[first:last, None].expand(span, n, -1).reshape(span * n, -1)  # (span * N, m)
    p_rows = points[None].expand(span, n, 3).reshape(span * n, 3)  # (span * N, 3)
    return q_rows[offset : offset + size], p_rows[offset : offset + size]


# ---------------------------------------------------------------------------------------
# Distance


@dataclass(frozen=True)
class DistanceResult:
    """Distances with leading axes P = (B,) paired or (B, N) cloud, float32 unless noted.

    distance: (*P, L), or (*P) when min_over_links.
    closest_link: int32 (*P) when min_over_links, else None.
    jacobian: dd/dq (*P, L, m), or (*P, m) of the closest link; None unless asked.
    point_gradient: dd/dp (*P, L, 3), or (*P, 3) of the closest link; None unless asked.
    """

    distance: np.ndarray
    closest_link: np.ndarray | None
    jacobian: np.ndarray | None
    point_gradient: np.ndarray | None


class DistanceWork:
    """A Distance query as samples.

    Args:
        q: (B, m) float32 on the network's device.
        points: (B, 3) when not ``cloud``, else (N, 3); float32, same device.
        n_links: L, the network's outputs.
        cloud: every point at every configuration (B * N samples) instead of paired (B).
        jacobian, point_gradient: also compute dd/dq, dd/dp.
        min_over_links: keep only the minimum over links, its link and its derivatives (with
            derivatives, a ``closest_only`` kind: those of the closest link alone are computed).
        smooth_min_temperature: with min_over_links, > 0 keeps the smooth minimum and its
            gradient instead (``rndf.smooth_min``); the link is still the hard minimum's.
    """

    def __init__(
        self,
        q: Tensor,
        points: Tensor,
        *,
        n_links: int,
        cloud: bool,
        jacobian: bool = False,
        point_gradient: bool = False,
        min_over_links: bool = False,
        smooth_min_temperature: float = 0.0,
    ) -> None:
        n_configs, n_joints = q.shape
        if not cloud and points.shape[0] != n_configs:
            raise ValueError(f"paired points must be (B={n_configs}, 3), got {tuple(points.shape)}")
        self.q, self.points, self.cloud = q, points, cloud
        self.n_points = points.shape[0]
        self.batch_shape = (n_configs, self.n_points) if cloud else (n_configs,)
        self.n_samples = math.prod(self.batch_shape)
        if smooth_min_temperature and not min_over_links:
            raise ValueError("smooth_min_temperature needs min_over_links")
        derivatives = min_over_links and (jacobian or point_gradient)
        self.kind = Kind(jacobian, point_gradient, derivatives,
                         smooth_min_temperature if derivatives else 0.0)
        self.min_over_links = min_over_links
        self.smooth_min_temperature = smooth_min_temperature
        self._sizes = (n_links, n_joints)
        # the results, (n_samples, ...): allocated by the first accept of a part, or taken
        # over from a pass that computed all of this work's samples at once (no copy)
        self._distance: np.ndarray | None = None
        self._closest: np.ndarray | None = None
        self._jacobian: np.ndarray | None = None
        self._gradient: np.ndarray | None = None

    def _allocate(self) -> None:
        n, (n_links, n_joints) = self.n_samples, self._sizes
        per_link = () if self.min_over_links else (n_links,)
        self._distance = np.zeros((n, *per_link), np.float32)
        self._closest = np.zeros(n, np.int32) if self.min_over_links else None
        self._jacobian = np.zeros((n, *per_link, n_joints), np.float32) if self.kind.wrt_q else None
        self._gradient = np.zeros((n, *per_link, 3), np.float32) if self.kind.wrt_p else None

    def inputs(self, start: int, stop: int) -> tuple[Tensor, Tensor]:
        """q (k, m), p (k, 3) of samples [start, stop)."""
        if not self.cloud:
            if start == 0 and stop == self.n_samples:  # a whole paired request: the tensors themselves
                return self.q, self.points
            return self.q[start:stop], self.points[start:stop]
        return grid_inputs(self.q, self.points, start, stop)

    def accept(self, start: int, stop: int, out: PassOutputs) -> None:
        """Store the outputs of samples [start, stop): d (k, L), dd_dq (k, L, m), dd_dp (k, L, 3),
        or for a closest_only kind ClosestOutputs (link (k,), dd_dq (k, m), dd_dp (k, 3))."""
        if self._distance is None:
            if start == 0 and stop == self.n_samples and not self.min_over_links:  # all at once
                self._distance = _numpy(out.d)
                self._jacobian = _numpy(out.dd_dq) if self.kind.wrt_q else None
                self._gradient = _numpy(out.dd_dp) if self.kind.wrt_p else None
                return
            self._allocate()
        if isinstance(out, SmoothOutputs):  # the smooth minimum, its gradient, the hard minimum's link
            self._distance[start:stop] = _numpy(out.d_smooth)
            self._closest[start:stop] = _numpy(out.link)
            if self._jacobian is not None:
                self._jacobian[start:stop] = _numpy(out.dd_dq)  # (k, m)
            if self._gradient is not None:
                self._gradient[start:stop] = _numpy(out.dd_dp)  # (k, 3)
            return
        if isinstance(out, ClosestOutputs):  # closest_only: the derivatives are the closest link's already
            self._distance[start:stop] = _numpy(out.d.gather(1, out.link[:, None])[:, 0])  # (k,)
            self._closest[start:stop] = _numpy(out.link)
            if self._jacobian is not None:
                self._jacobian[start:stop] = _numpy(out.dd_dq)  # (k, m)
            if self._gradient is not None:
                self._gradient[start:stop] = _numpy(out.dd_dp)  # (k, 3)
            return
        if self.min_over_links and self.smooth_min_temperature > 0:  # values alone: smooth them here
            smooth, _ = smooth_from_distances(out.d, self.smooth_min_temperature)
            self._distance[start:stop] = _numpy(smooth)
            self._closest[start:stop] = _numpy(out.d.min(dim=1).indices)
            return
        if self.min_over_links:
            d, link = out.d.min(dim=1)  # (k,), (k,): the first link on ties
            rows = torch.arange(d.shape[0], device=d.device)
            self._distance[start:stop] = _numpy(d)
            self._closest[start:stop] = _numpy(link)
            if self._jacobian is not None:
                self._jacobian[start:stop] = _numpy(out.dd_dq[rows, link])  # (k, m)
            if self._gradient is not None:
                self._gradient[start:stop] = _numpy(out.dd_dp[rows, link])  # (k, 3)
            return
        self._distance[start:stop] = _numpy(out.d)
        if self._jacobian is not None:
            self._jacobian[start:stop] = _numpy(out.dd_dq)
        if self._gradient is not None:
            self._gradient[start:stop] = _numpy(out.dd_dp)

    def result(self) -> DistanceResult:
        if self._distance is None:  # no samples
            self._allocate()

        def shaped(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a.reshape(*self.batch_shape, *a.shape[1:])

        return DistanceResult(
            shaped(self._distance), shaped(self._closest), shaped(self._jacobian), shaped(self._gradient)
        )


# ---------------------------------------------------------------------------------------
# Collision


@dataclass(frozen=True)
class CollisionResult:
    """Per configuration, minima over every link and every obstacle point.

    collided: bool (B,), min_distance < safety_margin.
    min_distance: float32 (B,), metres; +inf without obstacle points.
    closest_link, closest_point: int32 (B,); -1 without obstacle points.
    link_collided: bool (B, L) or None (unless asked).
    num_checked: configurations evaluated, None for all (stop_at_first_collision stops early;
        the entries after those are collided False, min_distance NaN, closest -1).
    """

    collided: np.ndarray
    min_distance: np.ndarray
    closest_link: np.ndarray
    closest_point: np.ndarray
    link_collided: np.ndarray | None
    num_checked: int | None = None


class CollisionWork:
    """A CheckCollision query as B * N samples, reduced pass by pass.

    Args:
        q: (B, m) float32 on the network's device.
        obstacles: (N, 3) float32, same device; N may be 0.
        safety_margin: metres, >= 0; collided means min distance < margin.
        n_links: L.
        link_collided: also track each link's minimum over the points.
    """

    kind = Kind(False, False)

    def __init__(
        self, q: Tensor, obstacles: Tensor, *, safety_margin: float, n_links: int, link_collided: bool = False
    ) -> None:
        self.q, self.obstacles, self.safety_margin = q, obstacles, float(safety_margin)
        n_configs, self.n_points = q.shape[0], obstacles.shape[0]
        self.n_samples = n_configs * self.n_points
        self._min = np.full(n_configs, np.inf, np.float32)
        self._link = np.full(n_configs, -1, np.int32)
        self._point = np.full(n_configs, -1, np.int32)
        self._link_min = np.full((n_configs, n_links), np.inf, np.float32) if link_collided else None

    def inputs(self, start: int, stop: int) -> tuple[Tensor, Tensor]:
        return grid_inputs(self.q, self.obstacles, start, stop)

    def accept(self, start: int, stop: int, out: Outputs) -> None:
        """Fold d (k, L) of samples [start, stop) into the running minima of their configurations."""
        n = self.n_points
        first, last = start // n, (stop - 1) // n + 1  # configurations [first, last) are touched
        # by numpy on the host (as the culled work does): a small pass's torch dispatch costs
        # several times more, and a device's d (k, L) is one copy
        self._accept_host(_numpy(out.d), start, stop, first, last)

    def _accept_host(self, d: np.ndarray, start: int, stop: int, first: int, last: int) -> None:
        """``accept`` for d (k, L) on the host: the same minima and the same ties (numpy's
        argmin, like torch's min, takes the first)."""
        n = self.n_points
        link = d.argmin(axis=1)  # (k,) the first link on ties
        d_point = d[np.arange(d.shape[0]), link]  # (k,)
        offset = start - first * n
        grid = np.full((last - first) * n, np.inf, np.float32)  # (configs * N,) padded with +inf
        grid[offset : offset + stop - start] = d_point
        grid_link = np.zeros((last - first) * n, np.int64)
        grid_link[offset : offset + stop - start] = link
        point = grid.reshape(-1, n).argmin(axis=1)  # (c,) the first point on ties
        rows = np.arange(last - first) * n + point
        best, best_link = grid[rows], grid_link[rows]
        better = best < self._min[first:last]  # strict: earlier points win ties
        self._min[first:last] = np.where(better, best, self._min[first:last])
        self._point[first:last] = np.where(better, point, self._point[first:last])
        self._link[first:last] = np.where(better, best_link, self._link[first:last])
        if self._link_min is not None:
            # samples are in configuration order: one segment per configuration touched
            bounds = np.maximum(np.arange(first, last) * n - start, 0)  # (c,) each one's first row
            link_min = np.minimum.reduceat(d, bounds, axis=0)  # (c, L)
            self._link_min[first:last] = np.minimum(self._link_min[first:last], link_min)

    def result(self) -> CollisionResult:
        margin = self.safety_margin
        return CollisionResult(
            collided=self._min < margin,
            min_distance=self._min,
            closest_link=self._link,
            closest_point=self._point,
            link_collided=None if self._link_min is None else self._link_min < margin,
        )


# ---------------------------------------------------------------------------------------


def run(work: DistanceWork | CollisionWork, evaluator: Evaluator, max_samples: int = 65536):
    """Compute ``work`` alone, in passes of at most ``max_samples``; returns its result."""
    for start in range(0, work.n_samples, max_samples):
        stop = min(start + max_samples, work.n_samples)
        q, p = work.inputs(start, stop)
        work.accept(start, stop, evaluator(work.kind, q, p))
    return work.result()
