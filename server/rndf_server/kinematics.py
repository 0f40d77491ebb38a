"""ForwardKinematics: link poses and geometric Jacobians of a served model's robot.

Every model is served with the kinematics of the robot description it was trained for:
``ServedModel.robot.urdf_text`` walked by ``rndf_server.chain_poses`` (built once per loaded
model, cached here). Poses and Jacobians are computed in float64 on the CPU and
sent as float32. Validation is ``rndf_client.kinematics``'s (the fake server applies it
too). Pure: knows nothing of gRPC.
"""

from __future__ import annotations

import logging
import threading
import weakref
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from rndf_client import kinematics as wire_kinematics
from rndf_client import wire
from rndf_client._gen.rndf.v1 import kinematics_pb2
from rndf_server.chain_poses import ChainPoses
from rndf_server.errors import InvalidArgument, ResourceExhausted, ServiceError
from rndf_server.registry import ModelRegistry, ServedModel

__all__ = ["ModelKinematics", "forward_kinematics", "kinematics_of"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Joint:
    """A movable joint: which column of q, its child link (whose frame is the joint's), its
    axis in that frame, and whether it slides."""

    column: int
    child: str
    axis: np.ndarray  # (3,)
    prismatic: bool


def _movable_joints(
    urdf_text: str, joint_names: tuple[str, ...]
) -> tuple[dict[str, _Joint], dict[str, tuple[str, str]]]:
    """The URDF's movable joints by name, and each link's (parent joint, parent link)."""
    joints: dict[str, _Joint] = {}
    parent_of: dict[str, tuple[str, str]] = {}
    for joint in ET.fromstring(urdf_text).iter("joint"):
        name, child, parent = joint.get("name", ""), joint.find("child"), joint.find("parent")
        if child is None or parent is None:
            continue
        parent_of[child.get("link", "")] = (name, parent.get("link", ""))
        if name in joint_names:
            axis_node = joint.find("axis")
            xyz = axis_node.get("xyz", "1 0 0") if axis_node is not None else "1 0 0"
            axis = np.array([float(x) for x in xyz.split()])
            prismatic = joint.get("type") == "prismatic"
            joints[name] = _Joint(
                joint_names.index(name), child.get("link", ""), axis / np.linalg.norm(axis), prismatic
            )
    return joints, parent_of


def _ancestors(link: str, joints: dict[str, _Joint], parent_of: dict[str, tuple[str, str]]) -> list[str]:
    """The movable joints between the root and ``link``."""
    chain: list[str] = []
    while link in parent_of:
        joint, link = parent_of[link]
        if joint in joints:
            chain.append(joint)
    return chain


class ModelKinematics:
    """Forward kinematics of one model's robot: the links of ``Model.robot.link_names`` as
    functions of the m joints of ``Model.robot.joints``.

    Poses are ``rndf_server.chain_poses``' (the URDF's tree walked in float64 numpy, what
    culling uses: tens of microseconds for a few configurations, where a torch walk pays its
    dispatch per joint); geometric Jacobians are built from the same pass: the column of joint
    j for link l is (z_j x (p_l - p_j), z_j) for a revolute joint and (z_j, 0) for a prismatic
    one, z_j and p_j the joint's axis and origin (its child link's frame) in the base frame, and
    zero where j is not between the root and l.
    """

    def __init__(self, urdf_text: str, joint_names: tuple[str, ...], link_names: tuple[str, ...]) -> None:
        joints, parent_of = _movable_joints(urdf_text, joint_names)
        missing = [name for name in joint_names if name not in joints]
        if missing:
            raise ValueError(f"the robot's URDF has no joints {missing}")
        self.link_names = link_names
        self._joints = [joints[name] for name in joint_names]  # (m,) in the column order of q
        # every link, then every joint's child link: one pass gives both
        self._chain = ChainPoses(urdf_text, joint_names, [*link_names, *(j.child for j in self._joints)])
        # (L, m) True where joint j moves link l
        self._moves = np.zeros((len(link_names), len(joint_names)), dtype=bool)
        for index, link in enumerate(link_names):
            for joint in _ancestors(link, joints, parent_of):
                self._moves[index, joints[joint].column] = True
        self.n_joints = len(joint_names)
        self._axes = np.stack([j.axis for j in self._joints]) if self._joints else np.zeros((0, 3))
        self._prismatic = np.array([j.prismatic for j in self._joints], dtype=bool)

    def poses(self, q: np.ndarray) -> np.ndarray:
        """q (B, m) -> link poses (B, L, 4, 4) float64, base frame."""
        if q.shape[0] == 0:
            return np.empty((0, len(self.link_names), 4, 4))
        return self._chain(q)[:, : len(self.link_names)]

    def poses_and_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q (B, m) -> poses (B, L, 4, 4) and geometric Jacobians (B, L, 6, m), float64."""
        n, n_links = q.shape[0], len(self.link_names)
        if n == 0:
            return np.empty((0, n_links, 4, 4)), np.zeros((0, n_links, 6, self.n_joints))
        frames = self._chain(q)
        poses, joint_poses = frames[:, :n_links], frames[:, n_links:]  # (B, L, 4, 4), (B, m, 4, 4)
        axes = np.einsum("bjik,jk->bji", joint_poses[..., :3, :3], self._axes)  # (B, m, 3)
        origins = joint_poses[..., :3, 3]  # (B, m, 3)
        prismatic = self._prismatic[None, None, :, None]
        lever = poses[:, :, None, :3, 3] - origins[:, None]  # (B, L, m, 3)
        linear = np.where(prismatic, axes[:, None], np.cross(axes[:, None], lever))
        angular = np.where(prismatic, 0.0, np.broadcast_to(axes[:, None], lever.shape))
        jacobian = np.concatenate([linear, angular], axis=-1) * self._moves[None, :, :, None]  # (B, L, m, 6)
        return poses, np.ascontiguousarray(jacobian.transpose(0, 1, 3, 2))

    def jacobians(self, q: np.ndarray) -> np.ndarray:
        """q (B, m) -> geometric Jacobians (B, L, 6, m) float64 of each link frame's origin
        (linear rows first), base frame; zero columns for joints that do not move a link."""
        return self.poses_and_jacobians(q)[1]


# one ModelKinematics per loaded model (ServedModel hashes by identity): a reloaded model
# directory brings new ServedModel objects, and the old entries go with them
_CACHE: weakref.WeakKeyDictionary[ServedModel, ModelKinematics] = weakref.WeakKeyDictionary()
_CACHE_LOCK = threading.Lock()


def kinematics_of(model: ServedModel) -> ModelKinematics:
    """The (cached) kinematics of ``model``'s robot. Raises InvalidArgument when the model
    carries no usable robot description."""
    with _CACHE_LOCK:
        cached = _CACHE.get(model)
        if cached is not None:
            return cached
        text = model.robot.urdf_text
        if not text:
            raise InvalidArgument(
                f"model_id: model {model.id!r} carries no robot description (URDF), so it has no "
                "forward kinematics"
            )
        try:
            built = ModelKinematics(text, tuple(model.robot.joint_names), tuple(model.robot.link_names))
        except Exception as exc:  # a checkpoint's URDF that the tree walk refuses
            logger.warning("model %s: no forward kinematics (%s)", model.id, exc)
            raise InvalidArgument(
                f"model_id: the robot description of model {model.id!r} gives no kinematic chain: {exc}"
            ) from None
        _CACHE[model] = built
        return built


def forward_kinematics(
    request: kinematics_pb2.ForwardKinematicsRequest, registry: ModelRegistry, limits: wire.Limits
) -> kinematics_pb2.ForwardKinematicsResponse:
    """Answer a ForwardKinematicsRequest. Raises InvalidArgument, NotFound, ResourceExhausted."""
    model = registry.resolve(request.model_id)
    try:
        inputs = wire_kinematics.check_forward_kinematics(request, model.spec, limits)
    except wire.RequestError as exc:
        exhausted = exc.code == "RESOURCE_EXHAUSTED"
        error: ServiceError = ResourceExhausted(exc.message) if exhausted else InvalidArgument(exc.message)
        raise error from None
    kinematics = kinematics_of(model)
    if inputs.jacobian:
        poses, jacobian = kinematics.poses_and_jacobians(inputs.q)
    else:
        poses, jacobian = kinematics.poses(inputs.q), None
    response = kinematics_pb2.ForwardKinematicsResponse(
        model_id=model.id, model_version=model.version, link_poses=wire.encode(poses)
    )
    if jacobian is not None:
        response.jacobian.CopyFrom(wire.encode(jacobian))
    return response
