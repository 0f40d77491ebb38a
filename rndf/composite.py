"""Composite models: several chain networks joined through an arm's kinematics, served as one.

An arm-hand system (the iiwa carrying the Allegro hand) is an arm model and the hand's chain
models (palm, fingers, thumb; ``rndf.arm_hand``). A *composite description*, a small JSON file
``<id>.composite.json`` beside the checkpoints it names, says how they join:

    {
      "format": "rndf-composite", "format_version": 1,
      "model_id": "iiwa-allegro", "model_version": "1.0.0", "description": "...",
      "arm": {"checkpoint": "iiwa-rndf-k64.safetensors", "robot": "iiwa",
              "urdf_sha256": "...", "mount_link": "lbr_iiwa_link_7"},
      "hand_mount": {"xyz": [0, 0, 0.14], "rpy": [0, 0, 0]},
      "chains": [
        {"name": "index", "checkpoint": "chains/allegro-finger.safetensors",
         "robot": "allegro-finger", "urdf_sha256": "...",
         "mount": {"xyz": [...], "rpy": [...]},
         "model_joints": ["joint_0.0", ...], "joints": ["joint_0.0", ...],
         "model_links": ["link_0.0", ...], "links": ["link_0.0", ...]},
        ...
      ],
      "evaluation": {...}
    }

- checkpoint paths are relative to the JSON file's folder;
- ``hand_mount`` is the hand frame in the arm's ``mount_link`` frame, each chain's ``mount``
  its base frame in the hand frame (URDF ``origin`` conventions: metres, fixed-axis roll, pitch,
  yaw in radians);
- ``model_joints`` / ``model_links`` are the chain checkpoint's own names (checked at load),
  ``joints`` / ``links`` the composite's names for them (one finger model serves the index,
  middle and ring fingers under three sets of names);
- ``evaluation`` (optional) holds the figures ``rndf-train eval --record`` measured.

The composite's joints are the arm's, then every chain's in order (the iiwa-allegro: 7 + 16 =
23); its links the arm's, then every chain's (8 + 21 = 29). Loading checks every checkpoint
(integrity digests, robot name and URDF hash, joint and link names) and fails naming the
chain and what differs.

Evaluation, for samples q (K, m), p (K, 3) in the arm's base frame: the arm network gives the
arm's links; the arm's forward kinematics gives the mount link's pose T (K, 4, 4); chain c sees
p moved into its base frame by (T M_hand M_c)^-1 and its own joints. Every part answers by its
network inside its own trained box (``rndf.domain``, in its own frame) and beyond it by its
links' bounding spheres (``rndf.far_field``: an exact lower bound, blended in from the box bound
over ``BAND_M``), so that a point far from the hand costs no finger network pass and gets
neither the network's extrapolation nor the box bound's loose answer. Derivatives: a chain's
dd/dq over its own joints from its network; over the arm's joints through the mount: a point
fixed in the world seen from a frame that moves with twist (v, w) of the mount link (its
geometric Jacobian column for joint j) moves in that frame as -R^T (v + w x (p - t)), so

    dd/dq_j = -g . (v_j + w_j x (p - t)),   g = R_c dd/dp_c  (the gradient in the base frame),

and dd/dp = g. ``min_distance_and_gradient`` computes every link's value, then the closest
link's derivatives only, one reverse pass per sample through that link's part.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rndf.bounded import BoundedNetwork, far_field_of
from rndf.checkpoint import Checkpoint, CheckpointError, RobotInfo, load_checkpoint
from rndf.composite_glue import MAX_WALK, CompositeGlue, HandWalk, composite_glue, contiguous
from rndf.domain import Domain
from rndf.far_field import SphereFarField
from rndf.fast import EagerEvaluator, FastRNDF, fast_evaluator
from rndf.kinematics import KinematicTree
from rndf.large_arrays import empty_float32
from rndf.meshes import origin_matrix
from rndf.networks import DistanceJacobian, MinDistanceGradient, check_inputs, check_links

__all__ = [
    "COMPOSITE_FORMAT",
    "COMPOSITE_FORMAT_VERSION",
    "COMPOSITE_SUFFIX",
    "ChainSpec",
    "CompositeDescription",
    "CompositeModel",
    "load_composite",
]

COMPOSITE_FORMAT = "rndf-composite"
COMPOSITE_FORMAT_VERSION = 1
COMPOSITE_SUFFIX = ".composite.json"

_TOP_KEYS = {"format", "format_version", "model_id", "model_version", "description", "arm",
             "hand_mount", "chains", "evaluation"}
_ARM_KEYS = {"checkpoint", "robot", "urdf_sha256", "mount_link"}
_CHAIN_KEYS = {"name", "checkpoint", "robot", "urdf_sha256", "mount", "model_joints", "joints",
               "model_links", "links"}


def _fail(path: Path | None, message: str) -> CheckpointError:
    where = f"composite {path}: " if path is not None else "composite: "
    return CheckpointError(where + message)


def _transform(value: Any, what: str, path: Path | None) -> np.ndarray:
    """{"xyz": [3], "rpy": [3]} -> (4, 4) float64."""
    if not isinstance(value, Mapping) or set(value) - {"xyz", "rpy"}:
        raise _fail(path, f"{what} must be {{'xyz': [x, y, z], 'rpy': [r, p, y]}}, got {value!r}")
    parts = []
    for key in ("xyz", "rpy"):
        numbers = value.get(key, [0.0, 0.0, 0.0])
        if (not isinstance(numbers, Sequence) or len(numbers) != 3
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                           for x in numbers)):
            raise _fail(path, f"{what}.{key} must be three finite numbers, got {numbers!r}")
        parts.append([float(x) for x in numbers])
    return origin_matrix(parts[0], parts[1])


def _names(value: Any, what: str, path: Path | None) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(x, str) and x for x in value):
        raise _fail(path, f"{what} must be a list of names, got {value!r}")
    return tuple(value)


def _text(data: Mapping[str, Any], key: str, what: str, path: Path | None) -> str:
    value = data.get(key)
    if not isinstance(value, str) or not value:
        raise _fail(path, f"{what}.{key} must be a non-empty string, got {value!r}")
    return value


@dataclass(frozen=True)
class ChainSpec:
    """One chain of a composite as its description gives it (see the module doc)."""

    name: str
    checkpoint: str
    robot: str
    urdf_sha256: str
    mount: np.ndarray  # (4, 4) the chain's base frame in the hand frame
    model_joints: tuple[str, ...]
    joints: tuple[str, ...]
    model_links: tuple[str, ...]
    links: tuple[str, ...]


@dataclass(frozen=True)
class CompositeDescription:
    """A parsed, checked composite description (no checkpoint loaded yet)."""

    model_id: str
    model_version: str
    description: str
    arm_checkpoint: str
    arm_robot: str
    arm_urdf_sha256: str
    mount_link: str
    hand_mount: np.ndarray  # (4, 4) the hand frame in the mount link's frame
    chains: tuple[ChainSpec, ...]
    evaluation: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @classmethod
    def from_dict(cls, data: Any, path: Path | None = None) -> CompositeDescription:
        if not isinstance(data, dict):
            raise _fail(path, "the file must hold a JSON object")
        if data.get("format") != COMPOSITE_FORMAT:
            raise _fail(path, f"format must be {COMPOSITE_FORMAT!r}, got {data.get('format')!r}")
        if data.get("format_version") != COMPOSITE_FORMAT_VERSION:
            raise _fail(path, f"format_version {data.get('format_version')!r} is not supported "
                              f"(this rndf reads {COMPOSITE_FORMAT_VERSION})")
        unknown = sorted(set(data) - _TOP_KEYS)
        if unknown:
            raise _fail(path, f"unknown keys {unknown}; known: {sorted(_TOP_KEYS)}")
        arm = data.get("arm")
        if not isinstance(arm, dict) or set(arm) - _ARM_KEYS:
            raise _fail(path, f"arm must be an object with keys {sorted(_ARM_KEYS)}, got {arm!r}")
        chains_data = data.get("chains")
        if not isinstance(chains_data, list) or not chains_data:
            raise _fail(path, "chains must be a non-empty list")
        chains = []
        for index, chain in enumerate(chains_data):
            what = f"chains[{index}]"
            if not isinstance(chain, dict):
                raise _fail(path, f"{what} must be an object")
            unknown = sorted(set(chain) - _CHAIN_KEYS)
            if unknown:
                raise _fail(path, f"{what}: unknown keys {unknown}; known: {sorted(_CHAIN_KEYS)}")
            spec = ChainSpec(
                name=_text(chain, "name", what, path),
                checkpoint=_text(chain, "checkpoint", what, path),
                robot=_text(chain, "robot", what, path),
                urdf_sha256=_text(chain, "urdf_sha256", what, path),
                mount=_transform(chain.get("mount", {}), f"{what}.mount", path),
                model_joints=_names(chain.get("model_joints", []), f"{what}.model_joints", path),
                joints=_names(chain.get("joints", []), f"{what}.joints", path),
                model_links=_names(chain.get("model_links"), f"{what}.model_links", path),
                links=_names(chain.get("links"), f"{what}.links", path),
            )
            if len(spec.joints) != len(spec.model_joints) or len(spec.links) != len(spec.model_links):
                raise _fail(path, f"{what} ({spec.name}): joints and model_joints, links and "
                                  "model_links must have one name each for the same items")
            if not spec.links:
                raise _fail(path, f"{what} ({spec.name}): a chain needs at least one link")
            chains.append(spec)
        description = cls(
            model_id=_text(data, "model_id", "composite", path),
            model_version=_text(data, "model_version", "composite", path),
            description=str(data.get("description", "")),
            arm_checkpoint=_text(arm, "checkpoint", "arm", path),
            arm_robot=_text(arm, "robot", "arm", path),
            arm_urdf_sha256=_text(arm, "urdf_sha256", "arm", path),
            mount_link=_text(arm, "mount_link", "arm", path),
            hand_mount=_transform(data.get("hand_mount", {}), "hand_mount", path),
            chains=tuple(chains),
            evaluation=dict(data.get("evaluation") or {}),
            path=path,
        )
        for what, names in (("chain", [c.name for c in chains]),
                            ("joint", [j for c in chains for j in c.joints]),
                            ("link", [lk for c in chains for lk in c.links])):
            repeated = sorted({n for n in names if names.count(n) > 1})
            if repeated:
                raise _fail(path, f"{what} names must be unique; repeated: {repeated}")
        return description

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> CompositeDescription:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise _fail(path, f"cannot read it: {exc}") from exc
        except json.JSONDecodeError as exc:
            raise _fail(path, f"not valid JSON: {exc}") from exc
        return cls.from_dict(data, path)

    def to_dict(self) -> dict[str, Any]:
        from rndf.assembly import matrix_to_xyz_rpy

        def transform(matrix: np.ndarray) -> dict[str, list[float]]:
            xyz, rpy = matrix_to_xyz_rpy(matrix)
            return {"xyz": [round(float(v), 12) for v in xyz], "rpy": [round(float(v), 12) for v in rpy]}

        data: dict[str, Any] = {
            "format": COMPOSITE_FORMAT,
            "format_version": COMPOSITE_FORMAT_VERSION,
            "model_id": self.model_id,
            "model_version": self.model_version,
            "description": self.description,
            "arm": {"checkpoint": self.arm_checkpoint, "robot": self.arm_robot,
                    "urdf_sha256": self.arm_urdf_sha256, "mount_link": self.mount_link},
            "hand_mount": transform(self.hand_mount),
            "chains": [
                {"name": c.name, "checkpoint": c.checkpoint, "robot": c.robot,
                 "urdf_sha256": c.urdf_sha256, "mount": transform(c.mount),
                 "model_joints": list(c.model_joints), "joints": list(c.joints),
                 "model_links": list(c.model_links), "links": list(c.links)}
                for c in self.chains
            ],
        }
        if self.evaluation:
            data["evaluation"] = self.evaluation
        return data

    def write(self, path: str | os.PathLike[str]) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


# ------------------------------------------------------------------------------ evaluation
@dataclass(eq=False)
class _Part:
    """One network of a composite: its evaluator held to its trained box (in its own frame),
    beyond it its links' bounding spheres (``rndf.bounded``), and where its joints and links go
    in the composite's."""

    name: str
    checkpoint: Checkpoint
    impl: FastRNDF | EagerEvaluator
    domain: Domain | None
    joint_index: slice  # the composite's q columns of this part's joints
    link_slice: slice  # the composite's links of this part
    mount: Tensor | None  # (4, 4) base frame in the hand frame; None: the arm (base frame)
    far_field: SphereFarField | None = None
    bounded: BoundedNetwork = field(init=False)

    def __post_init__(self) -> None:
        self.bounded = BoundedNetwork(self.impl, self.domain, self.far_field)

    @property
    def n_links(self) -> int:
        return int(self.link_slice.stop) - int(self.link_slice.start)

    def values(self, q: Tensor, p: Tensor) -> Tensor:
        """q (K, m_c), p (K, 3) in the part's frame -> d (K, L_c), bounded beyond the box."""
        return self.bounded.distance(q, p)

    def outputs(self, q: Tensor, p: Tensor, *, wrt_q: bool, wrt_p: bool) -> DistanceJacobian:
        """q (K, m_c), p (K, 3) -> d (K, L_c), dd_dq (K, L_c, m_c) | None, dd_dp (K, L_c, 3) | None."""
        return self.bounded.distance_and_jacobian(q, p, wrt_q=wrt_q, wrt_p=wrt_p)

    def link_gradient(self, q: Tensor, p: Tensor, link: Tensor, *, wrt_q: bool,
                      wrt_p: bool) -> tuple[Tensor | None, Tensor | None]:
        """The derivatives of one link per sample (link (K,) local indices), as ``outputs``
        gives them: (dd_dq (K, m_c) | None, dd_dp (K, 3) | None)."""
        out = self.bounded.min_distance_and_gradient(q, p, wrt_q=wrt_q, wrt_p=wrt_p, link=link)
        return out.dd_dq, out.dd_dp


class CompositeModel:
    """A loaded composite: evaluate it like one network (``rndf.fast``'s evaluator methods:
    ``distance``, ``distance_and_jacobian``, ``min_distance_and_gradient``), and its link
    poses (``link_poses``). Build it with :func:`load_composite`."""

    def __init__(self, description: CompositeDescription, arm: _Part, chains: list[_Part],
                 robot: RobotInfo, joint_types: tuple[str, ...], mount_chain: KinematicTree,
                 system_chain: KinematicTree,
                 device: torch.device, dtype: torch.dtype) -> None:
        self.description = description
        self.model_id = description.model_id
        self.model_version = description.model_version
        self.arm = arm
        self.chains = chains
        self.parts = [arm, *chains]
        self.robot = robot
        self.joint_types = joint_types
        self.device = device
        self.dtype = dtype
        self.n_joints = len(robot.joint_names)
        self.n_links = len(robot.link_names)
        self.n_arm_joints = arm.joint_index.stop
        self._mount_chain = mount_chain  # base -> mount link
        self._system_chain = system_chain  # the whole system's tree (robot.urdf_text)
        self._hand_mount = torch.as_tensor(description.hand_mount, dtype=dtype, device=device)
        self.chunk_samples = arm.impl.chunk_samples
        self.jacobian_chunk_samples = arm.impl.jacobian_chunk_samples
        self.workers = getattr(arm.impl, "workers", 1)
        self.values_kernel = getattr(arm.impl, "values_kernel", "torch")
        self.evaluation = description.evaluation
        self.domain = _system_box(arm, chains, description.hand_mount)
        self.glue = True  # assemble float32 CPU outputs by the compiled pass (rndf.composite_glue)
        # chains that share one network (the index, middle and ring fingers): evaluated together,
        # their rows stacked, in one pass of that network (one kernel call, one box and far-field
        # pass, not three)
        groups: dict[int, list[int]] = {}
        for index, chain in enumerate(chains):
            groups.setdefault(id(chain.impl), []).append(index)
        self._chain_groups = list(groups.values())
        # the arm's walk to the mount link for the compiled frames (None: a branching walk, or
        # mounts missing: the torch kinematics serve)
        walk = mount_chain.serial_walk()
        mounts = [c.mount.double().cpu().numpy() for c in chains if c.mount is not None]
        self._hand_walk = (HandWalk(walk, self.n_arm_joints, description.hand_mount, mounts)
                           if walk is not None and len(mounts) == len(chains) and len(walk[1]) <= MAX_WALK
                           else None)
        # the narrowest joint-limit widening of the parts' training samplers: the composite's
        # trained joint range (the server refuses q beyond it)
        expansions = [float(part.checkpoint.dataset.get("sampler", {}).get("limit_expansion", 0.0))
                      for part in self.parts]
        self.dataset = {"sampler": {"limit_expansion": min(expansions)}}

    @property
    def architecture(self) -> str:
        """E.g. "composite: arm rndf K=64, palm rndf K=64, ..." (what GetModel reports)."""
        parts = ", ".join(f"{part.name} {part.checkpoint.config.describe()}" for part in self.parts)
        return f"composite: {parts}"

    # ---------------------------------------------------------------- kinematics
    def _chain_frames(self, q: Tensor, with_jacobian: bool) -> tuple[Tensor, Tensor, Tensor | None]:
        """q (K, m) -> the hand frame's pose (K, 4, 4) in the base frame, every chain's base pose
        (chains, K, 4, 4), and when asked the hand frame's geometric Jacobian (K, 6, m_a) (rows v of
        its origin, then w). A q broadcast along its rows (a cloud's samples: row stride 0) is
        computed once and broadcast."""
        q_arm = q[:, : self.n_arm_joints]
        n = q_arm.shape[0]
        shared = n > 1 and q_arm.stride(0) == 0
        rows = q_arm[:1] if shared else q_arm
        compiled = self.glue and self._hand_walk is not None and CompositeGlue.takes(rows)
        glue = composite_glue() if compiled else None
        if glue is not None:
            assert self._hand_walk is not None
            hand, frames, jacobian = glue.frames(self._hand_walk, rows, with_jacobian=with_jacobian)
        else:
            fk = self._mount_chain.forward(rows)
            hand = fk.poses[:, 0] @ self._hand_mount  # (k, 4, 4): the mount link's pose times the mount
            frames = torch.stack([_compose(hand, c.mount) for c in self.chains if c.mount is not None])
            jacobian = self._mount_chain.geometric_jacobian(fk, hand[:, :3, 3], 0) if with_jacobian else None
        if shared:
            hand = hand.expand(n, 4, 4)
            frames = frames.expand(frames.shape[0], n, 4, 4)
            jacobian = None if jacobian is None else jacobian.expand(n, *jacobian.shape[1:])
        return hand, frames, jacobian

    @staticmethod
    def _into(frame: Tensor, p: Tensor) -> Tensor:
        """p (K, 3) in the base frame -> the frame (K, 4, 4)'s coordinates: R^T (p - t)."""
        return _rotate((p - frame[:, :3, 3])[:, None, :], frame[:, :3, :3].transpose(1, 2))[:, 0]

    def link_poses(self, q: Tensor) -> Tensor:
        """q (B, m) -> every link's pose (B, L, 4, 4) in the base frame, from the system's URDF
        (``robot.urdf_text``: the arm's and every chain's, joined at their mounts)."""
        self._check(q, torch.zeros(q.shape[0], 3, dtype=q.dtype, device=q.device))
        return self._system_chain.forward(q).poses

    # ---------------------------------------------------------------- evaluation
    def _check(self, q: Tensor, p: Tensor) -> None:
        check_inputs(q, p, self.n_joints)
        if q.dtype != self.dtype or q.device != self.device:
            raise ValueError(f"q and p are {q.dtype} on {q.device} but the composite is {self.dtype} "
                             f"on {self.device}; move them with .to(...)")

    def distance(self, q: Tensor, p: Tensor) -> Tensor:
        """q (K, m), p (K, 3) -> d (K, L)."""
        self._check(q, p)
        d = q.new_empty((q.shape[0], self.n_links))
        if q.shape[0] == 0:
            return d
        d[:, self.arm.link_slice] = self.arm.values(q[:, self.arm.joint_index], p)
        _, frames, _ = self._chain_frames(q, False)
        outputs = self._chain_outputs(q, p, self._chain_points(frames, p))
        for chain, out in zip(self.chains, outputs, strict=True):
            d[:, chain.link_slice] = out.d
        return d

    def _chain_points(self, frames: Tensor, p: Tensor) -> Tensor:
        """p (K, 3) in every chain's frame: (chains, K, 3) (compiled for float32 on the CPU)."""
        glue = composite_glue() if self.glue and CompositeGlue.takes(frames, p) else None
        if glue is not None:
            return glue.into(frames, p.contiguous())
        return torch.stack([self._into(frame, p) for frame in frames])

    def _chain_outputs(self, q: Tensor, p: Tensor, points: Tensor, derivatives: bool = False,
                       wrt_q: bool = False) -> list[DistanceJacobian]:
        """Every chain's outputs at p seen from its frame (``points`` (chains, K, 3)), in the order
        of ``chains``: d (K, L_c) and, with ``derivatives``, dd_dp (K, L_c, 3) and where
        ``wrt_q`` dd_dq (K, L_c, m_c). Chains
        that share a network go through it together, their rows stacked (G K rows), and get
        their rows back as views."""
        n = q.shape[0]
        outputs: list[DistanceJacobian | None] = [None] * len(self.chains)
        for group in self._chain_groups:
            part = self.chains[group[0]]
            q_c = [q[:, self.chains[i].joint_index] for i in group]
            stacked = len(group) > 1
            q_in = torch.cat(q_c) if stacked else q_c[0]
            consecutive = group == list(range(group[0], group[0] + len(group)))
            p_in = (points[group[0]: group[-1] + 1].reshape(-1, 3) if consecutive  # a view: no copy
                    else torch.cat([points[i] for i in group]))
            out = (part.outputs(q_in, p_in, wrt_q=wrt_q, wrt_p=True) if derivatives
                   else DistanceJacobian(part.values(q_in, p_in), None, None))
            for k, i in enumerate(group):
                rows = slice(k * n, (k + 1) * n)
                outputs[i] = (DistanceJacobian(out.d[rows], None if out.dd_dq is None else out.dd_dq[rows],
                                               None if out.dd_dp is None else out.dd_dp[rows])
                              if stacked else out)
        return [out for out in outputs if out is not None]

    def __call__(self, q: Tensor, p: Tensor) -> Tensor:
        return self.distance(q, p)

    def distance_and_jacobian(self, q: Tensor, p: Tensor, *, wrt_q: bool = True,
                              wrt_p: bool = False) -> DistanceJacobian:
        """q (K, m), p (K, 3) -> (d (K, L), dd_dq (K, L, m) | None, dd_dp (K, L, 3) | None)."""
        self._check(q, p)
        if not (wrt_q or wrt_p):
            return DistanceJacobian(self.distance(q, p), None, None)
        n = q.shape[0]
        if n == 0:
            return DistanceJacobian(q.new_empty((0, self.n_links)),
                                    q.new_zeros((0, self.n_links, self.n_joints)) if wrt_q else None,
                                    q.new_empty((0, self.n_links, 3)) if wrt_p else None)
        arm = self.arm.outputs(q[:, self.arm.joint_index], p, wrt_q=wrt_q, wrt_p=wrt_p)
        hand, frames, jacobian = self._chain_frames(q, wrt_q)
        chains = self._chain_outputs(q, p, self._chain_points(frames, p), derivatives=True, wrt_q=wrt_q)
        moving = None if jacobian is None else _hand_velocity(p, hand[:, :3, 3], jacobian)
        glue = composite_glue() if self.glue and CompositeGlue.takes(q, p) else None
        if glue is not None:
            return self._assemble_compiled(glue, arm, chains, frames, moving, wrt_q, wrt_p)
        return self._assemble(arm, chains, frames, moving, wrt_q, wrt_p)

    def _assemble(self, arm: DistanceJacobian, chains: list[DistanceJacobian], frames: Tensor,
                  moving: tuple[Tensor, Tensor, Tensor] | None, wrt_q: bool, wrt_p: bool) -> DistanceJacobian:
        """The composite's outputs from its parts' (torch): the arm's as they are; a chain's
        gradients turned into the base frame, g = R_c dd/dp_c, and its arm-joint columns through
        the mount (``_against``); zeros elsewhere."""
        n, m = arm.d.shape[0], self.n_joints
        d = arm.d.new_empty((n, self.n_links))
        dd_dq = arm.d.new_zeros((n, self.n_links, m)) if wrt_q else None
        dd_dp = arm.d.new_empty((n, self.n_links, 3)) if wrt_p else None
        d[:, self.arm.link_slice] = arm.d
        if dd_dq is not None and arm.dd_dq is not None:
            dd_dq[:, self.arm.link_slice, : self.n_arm_joints] = arm.dd_dq
        if dd_dp is not None and arm.dd_dp is not None:
            dd_dp[:, self.arm.link_slice] = arm.dd_dp
        # every hand link's gradient in the base frame: (K, L_hand, 3), the hand's links in the
        # composite's order (written in place, chain by chain)
        hand_links = slice(self.arm.n_links, self.n_links)
        g = (dd_dp[:, hand_links] if dd_dp is not None
             else arm.d.new_empty((n, self.n_links - self.arm.n_links, 3)))
        for chain, out, frame in zip(self.chains, chains, frames, strict=True):
            assert out.dd_dp is not None
            d[:, chain.link_slice] = out.d
            local = slice(chain.link_slice.start - self.arm.n_links, chain.link_slice.stop - self.arm.n_links)
            _rotate_into(out.dd_dp, frame[:, :3, :3], g[:, local])
            if dd_dq is not None:
                assert out.dd_dq is not None
                dd_dq[:, chain.link_slice, chain.joint_index] = out.dd_dq
        if dd_dq is not None:  # the arm's joints' columns of every hand link, through the mount
            assert moving is not None
            _against_into(g, moving, dd_dq[:, hand_links, : self.n_arm_joints])
        return DistanceJacobian(d, dd_dq, dd_dp)

    def _assemble_compiled(self, glue: CompositeGlue, arm: DistanceJacobian, chains: list[DistanceJacobian],
                           frames: Tensor, moving: tuple[Tensor, Tensor, Tensor] | None, wrt_q: bool,
                           wrt_p: bool) -> DistanceJacobian:
        """``_assemble`` in one compiled pass per part (``rndf.composite_glue``): each element of
        the outputs written once, no zeroed array and no temporaries."""
        n, m = arm.d.shape[0], self.n_joints
        d = arm.d.new_empty((n, self.n_links))
        # (n, L, m) reaches tens of MB: on huge pages (rndf.large_arrays), not faulted 4 KiB at a time
        dd_dq = empty_float32((n, self.n_links, m)) if wrt_q else None
        dd_dp = empty_float32((n, self.n_links, 3)) if wrt_p else None
        glue.part(arm.d.contiguous(), contiguous(arm.dd_dq), contiguous(arm.dd_dp), link0=0, joint0=0,
                  d=d, dd_dq=dd_dq, dd_dp=dd_dp)
        velocity = None if moving is None else torch.stack(moving, dim=1)  # (K, 3, m_a)
        for chain, out, frame in zip(self.chains, chains, frames, strict=True):
            pose = frame if frame.stride(0) == 0 else frame.contiguous()
            glue.part(out.d.contiguous(), contiguous(out.dd_dq), contiguous(out.dd_dp),
                      link0=int(chain.link_slice.start), joint0=int(chain.joint_index.start), d=d,
                      dd_dq=dd_dq, dd_dp=dd_dp, pose=pose, moving=velocity)
        return DistanceJacobian(d, dd_dq, dd_dp)

    def min_distance_and_gradient(self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False,
                                  link: Tensor | None = None) -> MinDistanceGradient:
        """q (K, m), p (K, 3) -> (d (K, L), link (K,) int64, dd_dq (K, m) | None, dd_dp (K, 3) |
        None): every link's distance and one link's derivatives per sample, the closest (the
        first minimum) or ``link``; one reverse pass per sample, through its link's part."""
        self._check(q, p)
        n = q.shape[0]
        if link is not None:
            check_links(link, n, self.n_links, q.device)
        d = self.distance(q, p)
        chosen = (d.min(dim=1).indices if n else q.new_empty(0, dtype=torch.int64)) if link is None else link
        if not (wrt_q or wrt_p):
            return MinDistanceGradient(d, chosen, None, None)
        dd_dq = q.new_zeros((n, self.n_joints)) if wrt_q else None
        dd_dp = q.new_empty((n, 3)) if wrt_p else None
        hand, frames, jacobian = self._chain_frames(q, wrt_q)
        for index, part in enumerate(self.parts):
            rows = ((chosen >= part.link_slice.start) & (chosen < part.link_slice.stop)).nonzero().squeeze(1)
            if rows.numel() == 0:
                continue
            local = chosen[rows] - part.link_slice.start
            q_part = q[rows][:, part.joint_index]
            if part is self.arm:
                g_q, g_p = part.link_gradient(q_part, p[rows], local, wrt_q=wrt_q, wrt_p=wrt_p)
                if dd_dq is not None and g_q is not None:
                    dd_dq[rows, : self.n_arm_joints] = g_q
                if dd_dp is not None and g_p is not None:
                    dd_dp[rows] = g_p
                continue
            frame = frames[index - 1][rows]
            g_q, g_local = part.link_gradient(
                q_part, self._into(frame, p[rows]), local, wrt_q=wrt_q, wrt_p=True)
            assert g_local is not None
            g = _rotate(g_local[:, None, :], frame[:, :3, :3])[:, 0]  # (k, 3) base frame
            if dd_dp is not None:
                dd_dp[rows] = g
            if dd_dq is not None:
                assert g_q is not None and jacobian is not None
                dd_dq[rows, part.joint_index] = g_q
                dd_dq[rows, : self.n_arm_joints] = _through_mount(
                    g[:, None], p[rows], hand[rows, :3, 3], jacobian[rows])[:, 0]
        return MinDistanceGradient(d, chosen, dd_dq, dd_dp)


def _through_mount(g: Tensor, p: Tensor, t_hand: Tensor, jacobian: Tensor) -> Tensor:
    """dd/dq over the arm's joints of a chain's links: g (K, L_c, 3) the links' gradients in the
    base frame, p (K, 3), t_hand (K, 3) the hand frame's origin, jacobian (K, 6, m_a) its
    geometric Jacobian (v of that origin, then w) -> (K, L_c, m_a) = -g . (v_j + w_j x (p - t_hand)):
    a world point seen from the moving hand moves against the hand's velocity at that point."""
    return _against(g, _hand_velocity(p, t_hand, jacobian))


def _hand_velocity(p: Tensor, t_hand: Tensor, jacobian: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The velocity at p (K, 3) of a point carried by the hand, per arm joint: v_j + w_j x (p -
    t_hand), by axis, (K, m_a) each (elementwise: the batched products and crosses over axes of 3
    run far below the arithmetic's speed on the CPU). The same for every chain's links."""
    v, w = jacobian[:, :3], jacobian[:, 3:]  # (K, 3, m_a) each
    r = p - t_hand  # (K, 3)
    return (v[:, 0] + w[:, 1] * r[:, 2, None] - w[:, 2] * r[:, 1, None],
            v[:, 1] + w[:, 2] * r[:, 0, None] - w[:, 0] * r[:, 2, None],
            v[:, 2] + w[:, 0] * r[:, 1, None] - w[:, 1] * r[:, 0, None])


def _against(g: Tensor, moving: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """-g . moving: g (K, L_c, 3), moving by axis (K, m_a) each -> (K, L_c, m_a)."""
    return -(g[:, :, 0, None] * moving[0][:, None] + g[:, :, 1, None] * moving[1][:, None]
             + g[:, :, 2, None] * moving[2][:, None])


def _against_into(g: Tensor, moving: tuple[Tensor, Tensor, Tensor], out: Tensor) -> None:
    """``out`` (K, L_c, m_a), a view into the caller's Jacobian, set to ``_against(g, moving)``:
    accumulated in one contiguous buffer, then copied (in-place products on the strided view
    run at half the speed)."""
    acc = torch.mul(g[:, :, 0, None], moving[0][:, None])
    acc.addcmul_(g[:, :, 1, None], moving[1][:, None])
    acc.addcmul_(g[:, :, 2, None], moving[2][:, None])
    out.copy_(acc.neg_())


def _rotate_into(vectors: Tensor, rotation: Tensor, out: Tensor) -> None:
    """``out`` (K, L, 3), a view into the caller's buffer, set to ``_rotate(vectors, rotation)``
    in place."""
    for i in range(3):
        axis = out[:, :, i]
        torch.mul(rotation[:, i, 0, None], vectors[:, :, 0], out=axis)
        axis.addcmul_(rotation[:, i, 1, None], vectors[:, :, 1])
        axis.addcmul_(rotation[:, i, 2, None], vectors[:, :, 2])


def _rotate(vectors: Tensor, rotation: Tensor) -> Tensor:
    """R v per row: vectors (K, L, 3), rotation (K, 3, 3) -> (K, L, 3), elementwise (see
    ``_through_mount``)."""
    return torch.stack([rotation[:, i, 0, None] * vectors[:, :, 0]
                        + rotation[:, i, 1, None] * vectors[:, :, 1]
                        + rotation[:, i, 2, None] * vectors[:, :, 2] for i in range(3)], dim=2)


def _compose(pose: Tensor, constant: Tensor) -> Tensor:
    """pose (K, 4, 4) @ constant (4, 4), elementwise: sum_l pose[:, :, l] constant[l] (see
    ``_through_mount``)."""
    return (pose[:, :, 0, None] * constant[0] + pose[:, :, 1, None] * constant[1]
            + pose[:, :, 2, None] * constant[2] + pose[:, :, 3, None] * constant[3])


def _system_box(arm: _Part, chains: Sequence[_Part], hand_mount: np.ndarray) -> Domain | None:
    """A box that holds every link at every configuration: the arm's trained box grown by the
    farthest any chain's trained box reaches from the mount link's origin (which the arm's box
    holds)."""
    if arm.domain is None:
        return None
    reach = 0.0
    for chain in chains:
        if chain.domain is None or chain.mount is None:
            return None
        lower, upper = chain.domain.lower, chain.domain.upper
        corners = np.array(np.meshgrid(*zip(lower, upper, strict=True))).reshape(3, -1).T  # (8, 3)
        transform = hand_mount @ chain.mount.double().cpu().numpy()
        in_mount_link = corners @ transform[:3, :3].T + transform[:3, 3]
        reach = max(reach, float(np.linalg.norm(in_mount_link, axis=1).max()))
    return Domain(tuple(x - reach for x in arm.domain.lower),  # type: ignore[arg-type]
                  tuple(x + reach for x in arm.domain.upper))  # type: ignore[arg-type]


def _joint_types(urdf_text: str, names: Sequence[str]) -> tuple[str, ...]:
    import xml.etree.ElementTree as ET

    types = {j.get("name", ""): j.get("type", "") for j in ET.fromstring(urdf_text).iter("joint")}
    return tuple(types.get(name, "") for name in names)


def load_composite(path: str | os.PathLike[str], *, device: torch.device | str = "cpu",
                   dtype: torch.dtype = torch.float32, chunk_samples: int = 0,
                   jacobian_chunk_samples: int = 0, workers: int = 0,
                   compute_path: str = "fast") -> CompositeModel:
    """Read a composite description, load and check every checkpoint it names, and build the
    model; CheckpointError names the chain and what is wrong. ``compute_path`` "fast"
    (``rndf.fast.fast_evaluator``) or "eager" (``EagerEvaluator``), chunks and workers as there."""
    path = Path(path)
    description = CompositeDescription.read(path)
    device = torch.device(device)
    folder = path.parent
    loaded: dict[Path, tuple[Checkpoint, FastRNDF | EagerEvaluator]] = {}

    def load(what: str, relative: str, robot: str,
             urdf_sha256: str) -> tuple[Checkpoint, FastRNDF | EagerEvaluator]:
        file = (folder / relative).resolve()
        if not file.is_file():
            raise _fail(path, f"{what}: checkpoint {relative!r} not found (looked for {file})")
        if file not in loaded:
            try:
                checkpoint = load_checkpoint(file, device=device, dtype=dtype)
            except CheckpointError as exc:
                raise _fail(path, f"{what}: checkpoint {relative!r} is refused: {exc}") from exc
            impl: FastRNDF | EagerEvaluator = (
                fast_evaluator(checkpoint.network, chunk_samples=chunk_samples,
                               jacobian_chunk_samples=jacobian_chunk_samples, workers=workers)
                if compute_path == "fast"
                else EagerEvaluator(checkpoint.network, chunk_samples=chunk_samples,
                                    jacobian_chunk_samples=jacobian_chunk_samples))
            loaded[file] = (checkpoint, impl)
        checkpoint, impl = loaded[file]
        if checkpoint.robot.name != robot or checkpoint.robot.urdf_sha256 != urdf_sha256:
            raise _fail(path, f"{what}: checkpoint {relative!r} is of robot {checkpoint.robot.name!r} "
                              f"(URDF sha256 {checkpoint.robot.urdf_sha256[:12]}...), the composite "
                              f"expects {robot!r} ({urdf_sha256[:12]}...)")
        return checkpoint, impl

    arm_checkpoint, arm_impl = load("arm", description.arm_checkpoint, description.arm_robot,
                                    description.arm_urdf_sha256)
    arm_robot = arm_checkpoint.robot
    try:
        mount_chain = KinematicTree.from_urdf(arm_robot.urdf_text, arm_robot.joint_names,
                                              [description.mount_link])
    except ValueError as exc:
        raise _fail(path, f"arm: mount link {description.mount_link!r}: {exc}") from exc
    mount_chain = mount_chain.to(dtype=dtype, device=device)
    m_arm, n_arm_links = len(arm_robot.joint_names), len(arm_robot.link_names)
    arm = _Part("arm", arm_checkpoint, arm_impl, arm_checkpoint.domain,
                slice(0, m_arm), slice(0, n_arm_links), None,
                _far_field("arm", arm_checkpoint, path, dtype, device))

    joint_names, link_names = list(arm_robot.joint_names), list(arm_robot.link_names)
    limits = [tuple(pair) for pair in arm_robot.joint_limits]
    joint_types = list(_joint_types(arm_robot.urdf_text, arm_robot.joint_names))
    chains = []
    for spec in description.chains:
        what = f"chain {spec.name!r}"
        checkpoint, impl = load(what, spec.checkpoint, spec.robot, spec.urdf_sha256)
        robot = checkpoint.robot
        if tuple(robot.joint_names) != spec.model_joints:
            raise _fail(path, f"{what}: checkpoint {spec.checkpoint!r} has joints {list(robot.joint_names)}, "
                              f"the composite names {list(spec.model_joints)} (model_joints)")
        if tuple(robot.link_names) != spec.model_links:
            raise _fail(path, f"{what}: checkpoint {spec.checkpoint!r} has links {list(robot.link_names)}, "
                              f"the composite names {list(spec.model_links)} (model_links)")
        clash = sorted((set(spec.joints) & set(joint_names)) | (set(spec.links) & set(link_names)))
        if clash:
            raise _fail(path, f"{what}: names {clash} are the arm's or another chain's")
        first_joint, first_link = len(joint_names), len(link_names)
        joint_names += spec.joints
        link_names += spec.links
        limits += [tuple(pair) for pair in robot.joint_limits]
        joint_types += _joint_types(robot.urdf_text, robot.joint_names)
        chains.append(_Part(
            spec.name, checkpoint, impl, checkpoint.domain,
            slice(first_joint, first_joint + len(spec.joints)),
            slice(first_link, first_link + len(spec.links)),
            torch.as_tensor(spec.mount, dtype=dtype, device=device),
            _far_field(what, checkpoint, path, dtype, device)))
    urdf_text = _system_urdf(description, arm_robot.urdf_text, [c.checkpoint.robot.urdf_text for c in chains])
    try:
        system_chain = KinematicTree.from_urdf(urdf_text, joint_names, link_names)
    except ValueError as exc:
        raise _fail(path, f"the joined URDF does not build a kinematic tree: {exc}") from exc
    robot_info = RobotInfo(
        name=description.model_id,
        joint_names=tuple(joint_names),
        joint_limits=tuple((float(lo), float(hi)) for lo, hi in limits),
        link_names=tuple(link_names),
        urdf_sha256=hashlib.sha256(urdf_text.encode()).hexdigest(),
        urdf_text=urdf_text,
        geometry="composite",
    )
    return CompositeModel(description, arm, chains, robot_info, tuple(joint_types), mount_chain,
                          system_chain.to(dtype=dtype, device=device), device, dtype)


def _far_field(what: str, checkpoint: Checkpoint, path: Path, dtype: torch.dtype,
               device: torch.device) -> SphereFarField | None:
    """The part's far field from its checkpoint's link_bounds (``rndf.bounded.far_field_of``)."""
    try:
        return far_field_of(checkpoint, dtype=dtype, device=device)
    except ValueError as exc:
        raise _fail(path, f"{what}: the far field of its link_bounds: {exc}") from exc


def _system_urdf(description: CompositeDescription, arm_urdf: str, chain_urdfs: Sequence[str]) -> str:
    """One URDF of the whole system, for its kinematics (``link_poses``, and what GetModel and
    ForwardKinematics serve): every chain's URDF renamed to the composite's joint and link
    names (other elements prefixed with the chain's name) and hung from the mount link at
    hand_mount x mount. Its meshes keep their URIs; the exact reference with resolvable meshes
    is the robot preset (``iiwa-allegro`` for the default composite)."""
    from rndf.assembly import attach, rename, root_link

    text = arm_urdf
    for spec, chain_urdf in zip(description.chains, chain_urdfs, strict=True):
        names = {**dict(zip(spec.model_joints, spec.joints, strict=True)),
                 **dict(zip(spec.model_links, spec.links, strict=True))}
        renamed = rename(chain_urdf, names, prefix=f"{spec.name}:")
        text = attach(text, renamed, name=description.model_id, parent_link=description.mount_link,
                      child_root=root_link(renamed), mount=description.hand_mount @ spec.mount,
                      joint_name=f"{spec.name}:mount")
    return text
