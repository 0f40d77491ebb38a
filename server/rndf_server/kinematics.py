"""ForwardKinematics: link poses and geometric Jacobians of a served model's robot.

Every model is served with the kinematics of the robot description it was trained for:
the pytorch-kinematics chain built from ``ServedModel.robot.urdf_text`` (built once per
loaded model, cached here). Poses and Jacobians are computed in float64 on the CPU and
sent as float32. Validation is ``rndf_client.kinematics``'s (the fake server applies it
too). Pure: knows nothing of gRPC.
"""

from __future__ import annotations

import logging
import threading
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rndf_client import kinematics as wire_kinematics
from rndf_client import wire
from rndf_client._gen.rndf.v1 import kinematics_pb2
from rndf_server.errors import InvalidArgument, ResourceExhausted, ServiceError
from rndf_server.registry import ModelRegistry, ServedModel

__all__ = ["ModelKinematics", "forward_kinematics", "kinematics_of"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class _LinkChain:
    """The serial chain from the base to one link, and which columns of q it reads."""

    serial: Any  # pytorch_kinematics.SerialChain
    columns: np.ndarray  # (k,) indices into q of the serial chain's joints, in its order


class ModelKinematics:
    """Forward kinematics of one model's robot: the links of ``Model.robot.link_names`` as
    functions of the m joints of ``Model.robot.joints``."""

    def __init__(self, urdf_text: str, joint_names: tuple[str, ...], link_names: tuple[str, ...]) -> None:
        import pytorch_kinematics as pk

        from rndf.robot import _build_chain

        tree = _build_chain(urdf_text)  # float32: pytorch-kinematics builds serial chains from it
        self.chain = _build_chain(urdf_text).to(dtype=torch.float64)
        self.link_names = link_names
        chain_joints = list(self.chain.get_joint_parameter_names())
        missing = [name for name in joint_names if name not in chain_joints]
        if missing:
            raise ValueError(f"the robot's URDF has no joints {missing}")
        self._chain_order = np.array([joint_names.index(name) for name in chain_joints])  # q -> chain
        frames = set(self.chain.get_frame_names(exclude_fixed=False))
        absent = [name for name in link_names if name not in frames]
        if absent:
            raise ValueError(f"the robot's URDF has no links {absent}")
        self._links: list[_LinkChain] = []
        for name in link_names:
            serial = pk.SerialChain(tree, name).to(dtype=torch.float64)
            names = serial.get_joint_parameter_names()
            self._links.append(_LinkChain(serial, np.array([joint_names.index(j) for j in names], dtype=int)))
        self.n_joints = len(joint_names)

    def poses(self, q: np.ndarray) -> np.ndarray:
        """q (B, m) -> link poses (B, L, 4, 4) float64, base frame."""
        n = q.shape[0]
        if n == 0:
            return np.empty((0, len(self.link_names), 4, 4))
        q_chain = torch.from_numpy(np.asarray(q, np.float64)[:, self._chain_order])  # (B, m) chain order
        frames = self.chain.forward_kinematics(q_chain)
        # L x (B, 4, 4) -> (B, L, 4, 4)
        return torch.stack([frames[name].get_matrix() for name in self.link_names], dim=1).numpy()

    def jacobians(self, q: np.ndarray) -> np.ndarray:
        """q (B, m) -> geometric Jacobians (B, L, 6, m) float64 of each link frame's origin
        (linear rows first), base frame; zero columns for joints that do not move a link."""
        n = q.shape[0]
        out = np.zeros((n, len(self.link_names), 6, self.n_joints))
        if n == 0:
            return out
        q64 = np.asarray(q, np.float64)
        for index, link in enumerate(self._links):
            if len(link.columns) == 0:  # a link fixed to the base
                continue
            jac = link.serial.jacobian(torch.from_numpy(q64[:, link.columns]))  # (B, 6, k)
            out[:, index][..., link.columns] = jac.numpy()  # (B, 6, k) into the link's columns
        return out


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
        except Exception as exc:  # a checkpoint's URDF that pytorch-kinematics refuses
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
    response = kinematics_pb2.ForwardKinematicsResponse(
        model_id=model.id,
        model_version=model.version,
        link_poses=wire.encode(kinematics.poses(inputs.q)),
    )
    if inputs.jacobian:
        response.jacobian.CopyFrom(wire.encode(kinematics.jacobians(inputs.q)))
    return response
