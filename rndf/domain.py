"""The box of points a model was trained on, and the answer for points outside it.

A network is trained on points inside a box (the dataset's workspace, in the robot's base
frame). Outside it, the output is an extrapolation with no bound: a GELU network grows
linearly away from its data, so a point a metre beyond the box may get any distance, a
negative one (a false collision) included. Every link lies inside the box, so for a point
p outside it, with c its projection on the box, a = |p - c| and b = d(c) the link's
distance at c, the projection onto a convex set gives |p - r|^2 >= a^2 + |c - r|^2 for
every point r of the link, and the triangle inequality d(p) <= a + b, so that for b >= 0

    sqrt(a^2 + b^2) <= d(p) <= a + b.

Outside the box the answer is that lower bound with the model's d(c) as b: never farther
than the truth (a planner keeps its margin; it is at least 1 / sqrt(2) of the truth, and
exact where p - c is perpendicular to the direction from c to the link), positive (no
false collisions), continuous at the box's faces (a = 0) and differentiable away from
them. It is the cheapest such answer: it needs the network at c only, no derivatives.
Where b < 0 (c inside the link, which a box that holds the robot leaves only to a model
error) it is a + b, equal to the bound at b = 0. Points inside the box pass through untouched.

    domain = Domain.from_points(p_train)              # or Domain.from_dict(metadata["domain"])
    c, outside = domain.project(p)                    # c: p clamped to the box
    d, dd_dq, dd_dp = domain.extend(p, c, outside, *network_outputs_at(q, c))
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["Domain"]


@dataclass(frozen=True)
class Domain:
    """An axis-aligned box, ``lower`` to ``upper`` (m, base frame), of the points a model
    was trained on."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def __post_init__(self) -> None:
        for name in ("lower", "upper"):
            value = getattr(self, name)
            if len(value) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in value):
                raise ValueError(f"domain {name} must be three finite numbers (m), got {value!r}")
        if not all(lo < hi for lo, hi in zip(self.lower, self.upper, strict=True)):
            raise ValueError(f"domain lower {self.lower} must be below upper {self.upper} on every axis")

    @classmethod
    def from_points(cls, points: Tensor) -> Domain:
        """The bounding box of points (N, 3)."""
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
            raise ValueError(f"points must be (N, 3) with N > 0, got {tuple(points.shape)}")
        lower = points.min(dim=0).values.tolist()
        upper = points.max(dim=0).values.tolist()
        return cls((float(lower[0]), float(lower[1]), float(lower[2])),
                   (float(upper[0]), float(upper[1]), float(upper[2])))

    def to_dict(self) -> dict[str, Any]:
        return {"frame": "base", "lower": list(self.lower), "upper": list(self.upper)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Domain:
        if not isinstance(data, dict) or data.get("frame") != "base":
            raise ValueError(f"a domain is {{'frame': 'base', 'lower': [...], 'upper': [...]}}, got {data!r}")
        return cls(tuple(data.get("lower", ())), tuple(data.get("upper", ())))

    def _bounds(self, like: Tensor) -> tuple[Tensor, Tensor]:
        return _bound_tensors(self.lower, self.upper, like.dtype, like.device)

    def bound_arrays(self, dtype: torch.dtype) -> tuple[np.ndarray, np.ndarray]:
        """The box's lower and upper corners (3,) as numpy arrays of ``dtype`` (float32 or
        float64; cached, not to be written to)."""
        return _bound_arrays(self.lower, self.upper, dtype)

    def project(self, p: Tensor) -> tuple[Tensor, Tensor]:
        """p (K, 3) -> (c (K, 3), p clamped to the box; outside (K,) bool, True where c != p).
        On the CPU by numpy: a small request's pass pays torch's dispatch per op several times
        over (the same values, as tensors sharing numpy's memory)."""
        if _numpy_ok(p):
            lower_np, upper_np = self.bound_arrays(p.dtype)
            p_np = p.numpy()
            c_np = np.minimum(np.maximum(p_np, lower_np), upper_np)
            return torch.from_numpy(c_np), torch.from_numpy((c_np != p_np).any(axis=1))
        lower, upper = self._bounds(p)
        c = torch.maximum(torch.minimum(p, upper), lower)
        return c, (c != p).any(dim=1)

    def extend(
        self,
        p: Tensor,
        c: Tensor,
        outside: Tensor,
        d: Tensor,
        dd_dq: Tensor | None = None,
        dd_dp: Tensor | None = None,
        *,
        in_place: bool = False,
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """The answer at p from the network's at c = project(p): d (K, L), dd_dq (K, L, m)
        and dd_dp (K, L, 3) at c (either derivative may be None) -> the same at p; rows
        not ``outside`` are as given (the inputs themselves where no row is outside, else
        copies; ``in_place``: the inputs, changed, whose caller owns them)."""
        if _numpy_ok(p, c, outside, d, *(t for t in (dd_dq, dd_dp) if t is not None)):
            return _extend_numpy(p, c, outside, d, dd_dq, dd_dp, in_place)
        rows = outside.nonzero().squeeze(1)
        if rows.numel() == 0:
            return d, dd_dq, dd_dp
        if not in_place:
            d = d.clone()
            dd_dq = None if dd_dq is None else dd_dq.clone()
            dd_dp = None if dd_dp is None else dd_dp.clone()
        delta = (p[rows] - c[rows])[:, None, :]             # (R, 1, 3), zero on the unclamped axes
        a = delta.norm(dim=2)                              # (R, 1)
        b = d[rows]                                        # (R, L)
        hypot = torch.sqrt(a * a + b * b)
        sure = b >= 0
        d_out = torch.where(sure, hypot, a + b)            # (R, L), > 0 where b >= 0
        # d d_out / d b: b / hypot on the bound, 1 below it; d d_out / d a: a / hypot, 1
        by_b = torch.where(sure, b / hypot, torch.ones_like(b))
        by_a = torch.where(sure, a / hypot, torch.ones_like(b))
        if dd_dq is not None:
            dd_dq[rows] = dd_dq[rows] * by_b[:, :, None]
        if dd_dp is not None:
            free = (delta == 0).to(p.dtype)                # (R, 1, 3): c moves with p on these axes
            # d a / d p = delta / a; d b / d p = dd_dp(c) on the free axes, 0 on the clamped
            dd_dp[rows] = by_b[:, :, None] * dd_dp[rows] * free + by_a[:, :, None] * delta / a[:, :, None]
        d[rows] = d_out
        return d, dd_dq, dd_dp


def _numpy_ok(*tensors: Tensor) -> bool:
    """Whether numpy can take these tensors as they are: CPU, no autograd, float32/64 or bool."""
    return all(t.device.type == "cpu" and not t.requires_grad
               and t.dtype in (torch.float32, torch.float64, torch.bool) for t in tensors)


def _extend_numpy(p: Tensor, c: Tensor, outside: Tensor, d: Tensor, dd_dq: Tensor | None,
                  dd_dp: Tensor | None, in_place: bool) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """``extend`` by numpy on the CPU (see ``project``): the same arithmetic. Every CPU pass
    takes this path, values alone or with derivatives, so that they round alike (a closest
    link's pass and the full per-link path must pick the same link among far ties)."""
    rows = np.flatnonzero(outside.numpy())
    if rows.size == 0:
        return d, dd_dq, dd_dp
    def own(t: Tensor) -> np.ndarray:
        return t.numpy() if in_place else t.numpy().copy()

    d_np = own(d)
    delta = (p.numpy()[rows] - c.numpy()[rows])[:, None, :]  # (R, 1, 3)
    a = np.sqrt((delta * delta).sum(axis=2))  # (R, 1)
    b = d_np[rows]  # (R, L)
    hypot = np.sqrt(a * a + b * b)
    sure = b >= 0
    with np.errstate(divide="ignore", invalid="ignore"):  # hypot = 0 only where sure is false
        by_b = np.where(sure, b / hypot, 1.0).astype(b.dtype)
        by_a = np.where(sure, a / hypot, 1.0).astype(b.dtype)
    d_np[rows] = np.where(sure, hypot, a + b)
    dq_out = dp_out = None
    if dd_dq is not None:
        dq_np = own(dd_dq)
        dq_np[rows] = dq_np[rows] * by_b[:, :, None]
        dq_out = torch.from_numpy(dq_np)
    if dd_dp is not None:
        dp_np = own(dd_dp)
        free = (delta == 0).astype(b.dtype)  # (R, 1, 3): c moves with p on these axes
        dp_np[rows] = by_b[:, :, None] * dp_np[rows] * free + by_a[:, :, None] * delta / a[:, :, None]
        dp_out = torch.from_numpy(dp_np)
    return torch.from_numpy(d_np), dq_out, dp_out


@functools.lru_cache(maxsize=64)
def _bound_arrays(lower: tuple[float, ...], upper: tuple[float, ...],
                  dtype: torch.dtype) -> tuple[np.ndarray, np.ndarray]:
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    return np.asarray(lower, dtype=np_dtype), np.asarray(upper, dtype=np_dtype)


@functools.lru_cache(maxsize=64)
def _bound_tensors(lower: tuple[float, ...], upper: tuple[float, ...], dtype: torch.dtype,
                   device: torch.device) -> tuple[Tensor, Tensor]:
    """(3,) tensors of the box's corners, made once per box, dtype and device (a request's
    hot path calls ``project``)."""
    return (torch.tensor(lower, dtype=dtype, device=device), torch.tensor(upper, dtype=dtype, device=device))
