"""Where the planner's distances and kinematics come from.

A backend answers these questions about the robot at one configuration q (m,):

* ``kinematics(q)``: link poses (L, 4, 4) and geometric Jacobians (L, 6, m), base frame;
* ``distances(q, points)``: every point's (N, 3) signed distance to every link, (N, L);
  ``distances_batch(qs, points)`` the same for B configurations at once, (B, N, L);
* ``point_jacobians(q, points, links)``: dd/dq (K, m) of link ``links[k]``'s distance to
  ``points[k]``, for K (point, link) pairs;
* ``closest(q, clouds)``: both composed: for each point cloud (N_k, 3) and each link, the
  link's signed distance to its closest point of the cloud (L,), which point that is (L,),
  and the distance's gradient dd/dq (L, m) at that point.

The planner asks ``distances`` at every point SLSQP tries and ``point_jacobians`` only where
SLSQP wants gradients (its line search's trial points need values only).
`ServiceBackend` asks the rndf server (one Distance call in cloud mode for ``distances``, one
in paired mode with Jacobians for ``point_jacobians``; one ForwardKinematics call per
``kinematics``). The exact backend (`rndf_grasp.exact`) answers the same from the robot's
meshes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from rndf_grasp.errors import ModelMissing

__all__ = ["MODEL_ID", "Backend", "Closest", "ServiceBackend", "closest_points", "split_closest"]

logger = logging.getLogger(__name__)

MODEL_ID = "iiwa-allegro"


@dataclass(frozen=True)
class Closest:
    """One cloud against every link: d (L,) metres, index (L,) into the cloud, jacobian (L, m)."""

    d: np.ndarray
    index: np.ndarray
    jacobian: np.ndarray


class Backend(Protocol):
    name: str
    joint_names: tuple[str, ...]
    link_names: tuple[str, ...]
    lower: np.ndarray  # (m,) joint limits
    upper: np.ndarray
    calls: int  # requests made (service calls, or exact evaluations)

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def kinematics_batch(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def distances(self, q: np.ndarray, points: np.ndarray) -> np.ndarray: ...

    def distances_batch(self, qs: np.ndarray, points: np.ndarray) -> np.ndarray: ...

    def point_jacobians(self, q: np.ndarray, points: np.ndarray, links: np.ndarray) -> np.ndarray: ...

    def closest(self, q: np.ndarray, clouds: list[np.ndarray]) -> list[Closest]: ...


def split_closest(d: np.ndarray, sizes: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """d (N, L) over concatenated clouds -> per cloud (min over its points (L,), argmin (L,))."""
    out, start = [], 0
    for size in sizes:
        block = d[start : start + size]  # (N_k, L)
        index = np.argmin(block, axis=0) if size else np.zeros(d.shape[1], dtype=np.int64)
        value = block[index, np.arange(d.shape[1])] if size else np.full(d.shape[1], np.inf)
        out.append((value, index))
        start += size
    return out


class ServiceBackend:
    """The rndf server's ``iiwa-allegro`` model, through the numpy SDK."""

    name = "service"

    def __init__(
        self, address: str, *, model_id: str = MODEL_ID, timeout: float = 30.0, token: str | None = None
    ) -> None:
        from rndf_client import DistanceClient, NotFound, RndfError

        self.client = DistanceClient(address, timeout=timeout, token=token, model_id=model_id)
        try:
            models = self.client.list_models()
        except RndfError as exc:
            raise ModelMissing(f"server {address}: cannot list its models ({exc})") from None
        ids = [m.id for m in models]
        if model_id not in ids:
            raise ModelMissing(
                f"server {address} does not serve the model {model_id!r} that the grasp planner needs "
                f"(it serves: {', '.join(ids) or 'none'}). Put {model_id}.composite.json and its chain "
                "checkpoints (bundled under rndf/models/) in the server's model directory, e.g. start "
                "`rndf-server` with its default --model-dir, or plan with --backend exact"
            )
        try:
            info = self.client.get_model(model_id)
        except NotFound as exc:  # unloaded between the two calls
            raise ModelMissing(str(exc)) from None
        self.model_id = model_id
        self.joint_names = info.joint_names
        self.link_names = info.link_names
        limits = info.joint_limits
        self.lower, self.upper = limits[:, 0], limits[:, 1]
        self.calls = 0

    def close(self) -> None:
        self.client.close()

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        poses, jac = self.kinematics_batch(np.asarray(q)[None])
        return poses[0], jac[0]

    def kinematics_batch(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q (B, m) -> poses (B, L, 4, 4), jacobians (B, L, 6, m), float64."""
        self.calls += 1
        result = self.client.forward_kinematics(np.asarray(q, np.float64), jacobian=True)
        return np.asarray(result.link_poses, np.float64), np.asarray(result.jacobian, np.float64)

    def distances(self, q: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(N, L) signed distances of every point to every link at q (one Distance call)."""
        self.calls += 1
        return np.asarray(self.client.distance(q, points, mode="cloud").d, np.float64)

    def distances_batch(self, qs: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(B, N, L) for B configurations qs (B, m) (one Distance call)."""
        self.calls += 1
        qs = np.asarray(qs, np.float64).reshape(-1, len(self.joint_names))
        return np.asarray(self.client.distance(qs, points, mode="cloud").d, np.float64).reshape(
            len(qs), len(points), len(self.link_names)
        )

    def point_jacobians(self, q: np.ndarray, points: np.ndarray, links: np.ndarray) -> np.ndarray:
        """(K, m) dd/dq of link ``links[k]`` at ``points[k]`` (one paired Distance call)."""
        self.calls += 1
        q_rows = np.repeat(np.asarray(q, np.float64)[None], len(points), axis=0)
        result = self.client.distance(q_rows, points, mode="paired", jacobian=True)
        jac = np.asarray(result.jacobian, np.float64)  # (K, L, m)
        return jac[np.arange(len(points)), np.asarray(links)]

    def closest(self, q: np.ndarray, clouds: list[np.ndarray]) -> list[Closest]:
        return closest_points(self, q, clouds)


def closest_points(backend: Backend, q: np.ndarray, clouds: list[np.ndarray]) -> list[Closest]:
    """Each link's closest point of each cloud and its dd/dq, from ``distances`` (every
    point) and ``point_jacobians`` (each link at its closest point of each cloud only)."""
    sizes = [len(c) for c in clouds]
    points = np.concatenate([np.asarray(c, np.float64).reshape(-1, 3) for c in clouds])
    n_links = len(backend.link_names)
    if len(points) == 0:
        return [Closest(np.full(n_links, np.inf), np.zeros(n_links, int), np.zeros((n_links, len(q))))] * len(
            clouds
        )
    per_cloud = split_closest(backend.distances(q, points), sizes)
    offsets = np.cumsum([0, *sizes[:-1]])
    filled = [k for k in range(len(clouds)) if sizes[k]]
    rows = np.concatenate([offsets[k] + per_cloud[k][1] for k in filled])  # (K*L,)
    links = np.tile(np.arange(n_links), len(filled))
    own = backend.point_jacobians(q, points[rows], links)  # (K*L, m)
    out = []
    for k, (value, index) in enumerate(per_cloud):
        if sizes[k]:
            j = filled.index(k)
            out.append(Closest(value, index, own[j * n_links : (j + 1) * n_links]))
        else:
            out.append(Closest(value, index, np.zeros((n_links, len(q)))))
    return out
