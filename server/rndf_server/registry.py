"""The models a server holds, by id: ``ServedModel`` (one checked checkpoint, ready to
evaluate) and ``ModelRegistry`` (an immutable id -> model mapping with the default id).
Loading a directory, and reloading it, is ``hosting.ModelHost``'s job. Pure: knows
nothing of gRPC.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from rndf.checkpoint import Checkpoint, RobotInfo
from rndf.composite import CompositeModel
from rndf.networks import DistanceNetwork
from rndf_client.wire import ModelSpec
from rndf_server.errors import NotFound, StartupError

__all__ = ["ModelRegistry", "ServedModel", "resolve_device"]

logger = logging.getLogger(__name__)

JOINT_TYPES = ("revolute", "continuous", "prismatic")


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda:N when available, else cpu; ``cuda`` without a GPU is a StartupError."""
    from rndf.device import DeviceUnavailable
    from rndf.device import resolve_device as resolve

    try:
        return resolve(name)  # with its index, so that logs and Model.device say "cuda:0"
    except DeviceUnavailable as exc:
        raise StartupError(str(exc)) from exc


def _joint_types(robot: RobotInfo) -> tuple[str, ...]:
    """Per joint of ``robot.joint_names``: "revolute", "continuous", "prismatic" or "" when
    unknown. RobotInfo records no types, so they are read from the URDF text when present."""
    types: dict[str, str] = {}
    if robot.urdf_text:
        try:
            root = ET.fromstring(robot.urdf_text)
            types = {j.get("name", ""): j.get("type", "") for j in root.iter("joint")}
        except ET.ParseError as exc:
            logger.warning("robot %s: URDF text does not parse (%s); joint types unknown", robot.name, exc)
    return tuple(t if (t := types.get(name, "")) in JOINT_TYPES else "" for name in robot.joint_names)


def _limit_expansion(source: Checkpoint | CompositeModel) -> float:
    """The training sampler's joint-limit widening (a fraction of each range), 0 if unrecorded."""
    sampler = source.dataset.get("sampler")
    value = sampler.get("limit_expansion", 0.0) if isinstance(sampler, dict) else 0.0
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0 <= value < 1:
        logger.warning("model %s: dataset limit_expansion %r ignored", source.model_id, value)
        return 0.0
    return float(value)


@dataclass(frozen=True, eq=False)
class ServedModel:
    """One loaded checkpoint, ready to evaluate.

    Attributes:
        id, version: the checkpoint's model_id and model_version.
        network: the network in eval mode on ``device``, float32; or a composite model
            (``rndf.composite``: several networks joined through an arm's kinematics), which
            evaluates like one.
        checkpoint: the loaded checkpoint, or the composite (both give ``domain``,
            ``evaluation`` and ``dataset``).
        robot: joint names (m,), joint limits (m, 2), link names (L,).
        joint_types: (m,) "revolute" | "continuous" | "prismatic" | "" (unknown).
        lower, upper: (m,) float64 limits to check strictly; -inf/+inf where the joint has
            none (continuous joints, non-finite limits).
        trained_lower, trained_upper: (m,) float64, the joint domain the model was trained
            on: the limits widened by the sampler's ``limit_expansion`` (a fraction of each
            range, split over both ends) recorded in the checkpoint's dataset record; the
            limits themselves when none is recorded. Beyond it the network extrapolates
            without bound, so the server refuses (or clamps) such configurations.
    """

    id: str
    version: str
    network: DistanceNetwork | CompositeModel
    robot: RobotInfo
    joint_types: tuple[str, ...]
    device: torch.device
    checkpoint: Checkpoint | CompositeModel = field(repr=False)
    lower: np.ndarray = field(repr=False)
    upper: np.ndarray = field(repr=False)
    trained_lower: np.ndarray = field(repr=False)
    trained_upper: np.ndarray = field(repr=False)
    spec: ModelSpec = field(repr=False)  # what request validation needs (rndf_client.wire)

    @classmethod
    def from_checkpoint(cls, checkpoint: Checkpoint, device: torch.device) -> ServedModel:
        return cls._build(checkpoint, checkpoint.network, _joint_types(checkpoint.robot), device)

    @classmethod
    def from_composite(cls, composite: CompositeModel, device: torch.device) -> ServedModel:
        """A composite model (``rndf.composite.load_composite``), served like a checkpoint."""
        types = tuple(t if t in JOINT_TYPES else "" for t in composite.joint_types)
        return cls._build(composite, composite, types, device)

    @classmethod
    def _build(cls, source: Checkpoint | CompositeModel, network: DistanceNetwork | CompositeModel,
               joint_types: tuple[str, ...], device: torch.device) -> ServedModel:
        robot = source.robot
        limits = np.array(robot.joint_limits, dtype=np.float64).reshape(-1, 2)
        unlimited = np.array([t == "continuous" for t in joint_types], dtype=bool)
        lower = np.where(unlimited | ~np.isfinite(limits[:, 0]), -np.inf, limits[:, 0])
        upper = np.where(unlimited | ~np.isfinite(limits[:, 1]), np.inf, limits[:, 1])
        pad = 0.5 * _limit_expansion(source) * (upper - lower)  # inf - inf = nan where unlimited
        pad = np.where(np.isfinite(pad), pad, 0.0)
        spec = ModelSpec(
            n_joints=len(robot.joint_names),
            n_links=len(robot.link_names),
            joint_names=tuple(robot.joint_names),
            lower=lower,
            upper=upper,
            trained_lower=lower - pad,
            trained_upper=upper + pad,
        )
        return cls(
            id=source.model_id,
            version=source.model_version,
            network=network,
            robot=robot,
            joint_types=joint_types,
            device=device,
            checkpoint=source,
            lower=lower,
            upper=upper,
            trained_lower=spec.trained_lower,
            trained_upper=spec.trained_upper,
            spec=spec,
        )

    @property
    def n_joints(self) -> int:
        return len(self.robot.joint_names)

    @property
    def n_links(self) -> int:
        return len(self.robot.link_names)

    @property
    def architecture(self) -> str:
        if isinstance(self.network, CompositeModel):
            return self.network.architecture
        return self.network.config.arch

    @property
    def evaluation(self) -> Mapping[str, Any]:
        return self.checkpoint.evaluation

    def has_limits(self, joint: int) -> bool:
        return math.isfinite(self.lower[joint]) and math.isfinite(self.upper[joint])


class ModelRegistry(Mapping[str, ServedModel]):
    """Loaded models by id (iterates in id order), and the default model's id."""

    def __init__(
        self, models: Mapping[str, ServedModel], default_id: str = "", *, require_default: bool = True
    ) -> None:
        self._models = dict(sorted(models.items()))
        if require_default and default_id and default_id not in self._models:
            raise StartupError(
                f"default model {default_id!r} is not loaded; loaded: {sorted(self._models) or 'none'}"
            )
        self.default_id = default_id or next(iter(self._models), "")

    def __getitem__(self, model_id: str) -> ServedModel:
        return self._models[model_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self._models)

    def __len__(self) -> int:
        return len(self._models)

    def resolve(self, model_id: str) -> ServedModel:
        """The model ``model_id``, or the default one for "". Raises NotFound."""
        if not self._models:
            raise NotFound("model_id: this server has no model loaded")
        key = model_id or self.default_id
        try:
            return self._models[key]
        except KeyError:
            if not model_id:
                raise NotFound(
                    f"model_id: empty, and the default model {self.default_id!r} is not loaded now; "
                    f"loaded: {', '.join(self._models)}"
                ) from None
            shown = model_id if len(model_id) <= 80 else model_id[:60] + f"... ({len(model_id)} characters)"
            raise NotFound(
                f"model_id: unknown model {shown!r}; loaded: {', '.join(self._models)}"
            ) from None
