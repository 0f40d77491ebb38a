"""Checkpoint format: one ``.safetensors`` file holding the weights and, in its
header, the JSON metadata needed to rebuild, validate and describe the model.

Metadata (``metadata["rndf"]``, a JSON object):

    format, format_version   "rndf-checkpoint", CHECKPOINT_FORMAT_VERSION
    model_id, model_version  e.g. "iiwa-rndf-k64", "1.0.0"
    network                  NetworkConfig.to_dict()
    robot                    name, urdf_text, urdf_sha256, geometry, joint_names,
                             joint_limits [[lo, hi], ...], link_names
    units, sign              {"length": "m", "angle": "rad"}, "negative inside"
    parameters               number of trainable parameters (checked on load)
    dataset                  manifest_sha256 and settings of the training data
    domain                   optional: the box of the training points, {"frame": "base",
                             "lower": [x, y, z], "upper": [x, y, z]} (rndf.domain), outside
                             which the server answers a bound instead of the extrapolation
    link_bounds              optional: per-link bounding spheres in the link frames and the
                             culling slack (rndf.bounds), which the server culls points by
    training, evaluation     free-form records (settings, time, hardware; figures)
    created, rndf_version
    integrity                {"algorithm": "sha256", "tensors": {name: digest},
                             "metadata": {key: digest}}: a digest of every weight tensor
                             (its dtype, shape and bytes) and of every other metadata field
                             (canonical JSON), written last

Loading checks all of it and raises :class:`CheckpointError` saying what is wrong: a
flipped byte in a weight, or an edited version, accuracy figure, joint limit or box, is
refused with the name of the tensor or field that does not match. The digests catch
corruption and careless edits; they are not a signature (whoever can rewrite the file can
rewrite its digests too). Checkpoints of format version 1 have no digests: loading refuses
them unless ``require_integrity=False``; ``seal_checkpoint`` adds the digests to one.
One file means weights and metadata can never be separated or mismatched.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from rndf.bounds import LinkBounds
from rndf.domain import Domain
from rndf.networks import DistanceNetwork, NetworkConfig, build_network, count_parameters

if TYPE_CHECKING:
    from rndf.robot import RobotDescription

__all__ = [
    "CHECKPOINT_FORMAT_VERSION",
    "Checkpoint",
    "CheckpointError",
    "RobotInfo",
    "load_checkpoint",
    "record_domain",
    "record_evaluation",
    "record_link_bounds",
    "save_checkpoint",
    "seal_checkpoint",
]

CHECKPOINT_FORMAT_VERSION = 2  # 2: with integrity digests; 1 (no digests) loads only when asked
_METADATA_KEY = "rndf"
_INTEGRITY_KEY = "integrity"
_REQUIRED = ("format", "format_version", "model_id", "model_version", "network", "robot",
             "units", "sign", "parameters")


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, inconsistent, or not for the robot asked for."""


@dataclass(frozen=True)
class RobotInfo:
    """What a checkpoint records about its robot (enough to serve it without the URDF)."""

    name: str
    joint_names: tuple[str, ...]
    joint_limits: tuple[tuple[float, float], ...]
    link_names: tuple[str, ...]
    urdf_sha256: str
    urdf_text: str = ""
    geometry: str = "collision"

    @classmethod
    def from_description(cls, robot: RobotDescription) -> RobotInfo:
        """From an :class:`rndf.robot.RobotDescription`."""
        return cls(
            name=robot.name,
            joint_names=tuple(robot.joint_names),
            joint_limits=tuple((float(lo), float(hi)) for lo, hi in robot.joint_limits),
            link_names=tuple(robot.link_names),
            urdf_sha256=robot.urdf_sha256,
            urdf_text=robot.urdf_text,
            geometry=robot.geometry,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "joint_names": list(self.joint_names),
            "joint_limits": [list(pair) for pair in self.joint_limits],
            "link_names": list(self.link_names),
            "urdf_sha256": self.urdf_sha256,
            "urdf_text": self.urdf_text,
            "geometry": self.geometry,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotInfo:
        try:
            info = cls(
                name=str(d["name"]),
                joint_names=tuple(d["joint_names"]),
                joint_limits=tuple((float(lo), float(hi)) for lo, hi in d["joint_limits"]),
                link_names=tuple(d["link_names"]),
                urdf_sha256=str(d["urdf_sha256"]),
                urdf_text=str(d.get("urdf_text", "")),
                geometry=str(d.get("geometry", "collision")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"robot metadata is incomplete or malformed: {exc!r}") from exc
        if len(info.joint_limits) != len(info.joint_names):
            raise CheckpointError("robot metadata: joint_limits and joint_names differ in length")
        if info.urdf_text and hashlib.sha256(info.urdf_text.encode()).hexdigest() != info.urdf_sha256:
            raise CheckpointError("robot metadata: urdf_text does not match urdf_sha256")
        return info


@dataclass(frozen=True, eq=False)
class Checkpoint:
    """A loaded (or about to be saved) model with its metadata."""

    network: DistanceNetwork
    model_id: str
    model_version: str
    robot: RobotInfo
    dataset: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    evaluation: dict[str, Any] = field(default_factory=dict)
    domain: Domain | None = None  # the training points' box; None: not recorded (older checkpoints)
    link_bounds: LinkBounds | None = None  # per-link bounding spheres; None: not recorded
    created: str = ""
    path: Path | None = None

    @property
    def config(self) -> NetworkConfig:
        return self.network.config

    def metadata(self) -> dict[str, Any]:
        from rndf import __version__

        return {
            "format": "rndf-checkpoint",
            "format_version": CHECKPOINT_FORMAT_VERSION,
            "model_id": self.model_id,
            "model_version": self.model_version,
            "network": self.config.to_dict(),
            "robot": self.robot.to_dict(),
            "units": {"length": "m", "angle": "rad"},
            "sign": "negative inside",
            "parameters": count_parameters(self.network),
            "dataset": self.dataset,
            **({} if self.domain is None else {"domain": self.domain.to_dict()}),
            **({} if self.link_bounds is None else {"link_bounds": self.link_bounds.to_dict()}),
            "training": self.training,
            "evaluation": self.evaluation,
            "created": self.created or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "rndf_version": __version__,
        }


def _tensor_digest(tensor: torch.Tensor) -> str:
    """sha256 of a CPU tensor's dtype, shape and bytes as stored."""
    tensor = tensor.detach().to("cpu").contiguous()
    h = hashlib.sha256(f"{tensor.dtype}:{list(tensor.shape)}:".encode())
    h.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return h.hexdigest()


def _field_digest(value: Any) -> str:
    """sha256 of a metadata field as canonical JSON (sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _integrity(tensors: dict[str, torch.Tensor], metadata: dict[str, Any]) -> dict[str, Any]:
    return {
        "algorithm": "sha256",
        "tensors": {name: _tensor_digest(t) for name, t in sorted(tensors.items())},
        "metadata": {k: _field_digest(v) for k, v in sorted(metadata.items()) if k != _INTEGRITY_KEY},
    }


def _check_integrity(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, Any]) -> None:
    """Raise CheckpointError naming the first tensor or metadata field whose digest differs."""
    record = metadata.get(_INTEGRITY_KEY)
    if not isinstance(record, dict) or record.get("algorithm") != "sha256":
        raise CheckpointError(f"{path}: the integrity record is missing or malformed")
    expected = _integrity(tensors, metadata)
    for section, what in (("tensors", "weight"), ("metadata", "metadata field")):
        recorded, actual = record.get(section), expected[section]
        if not isinstance(recorded, dict):
            raise CheckpointError(f"{path}: the integrity record has no {section!r} section")
        for name in sorted(set(recorded) | set(actual)):
            if name not in actual:
                raise CheckpointError(f"{path}: {what} {name!r} is recorded in the integrity record "
                                      "but missing from the file")
            if name not in recorded:
                raise CheckpointError(f"{path}: {what} {name!r} was added after the checkpoint was "
                                      "written (not in its integrity record)")
            if recorded[name] != actual[name]:
                raise CheckpointError(
                    f"{path}: {what} {name!r} does not match its recorded sha256 digest: the file was "
                    "altered or corrupted after it was written; refusing it")


def _write(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, Any]) -> Path:
    """Write tensors and metadata, with a fresh integrity record, atomically to ``path``."""
    from safetensors.torch import save_file

    metadata = {k: v for k, v in metadata.items() if k != _INTEGRITY_KEY}
    metadata["format_version"] = CHECKPOINT_FORMAT_VERSION
    # a JSON round trip first, so that the digests are of exactly what loading will read
    metadata = json.loads(json.dumps(metadata))
    metadata[_INTEGRITY_KEY] = _integrity(tensors, metadata)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata={_METADATA_KEY: json.dumps(metadata)})
    os.chmod(tmp, 0o644)  # a model file is not a secret (safetensors writes 0600 in some setups)
    os.replace(tmp, path)
    return path


def save_checkpoint(checkpoint: Checkpoint, path: str | os.PathLike[str]) -> Path:
    """Write ``checkpoint`` atomically to ``path`` (a ``.safetensors`` file)."""
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous()
               for k, v in checkpoint.network.state_dict().items()}
    return _write(Path(path), tensors, checkpoint.metadata())


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON metadata of a checkpoint, without loading its weights."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get(_METADATA_KEY)
    except Exception as exc:  # safetensors raises its own error types for bad files
        raise CheckpointError(f"{path} is not a readable safetensors file "
                              f"(truncated or corrupt?): {exc}") from exc
    if raw is None:
        raise CheckpointError(f"{path} has no rndf metadata; it is not an rndf checkpoint")
    try:
        metadata = json.loads(raw)
    except ValueError as exc:
        raise CheckpointError(f"{path}: rndf metadata is not valid JSON: {exc}") from exc
    if not isinstance(metadata, dict):
        raise CheckpointError(f"{path}: rndf metadata is not a JSON object")
    return metadata


def load_checkpoint(
    path: str | os.PathLike[str],
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    expect_robot: str | None = None,
    expect_urdf_sha256: str | None = None,
    require_integrity: bool = True,
) -> Checkpoint:
    """Load and validate a checkpoint; the network is in eval mode on ``device``.

    expect_robot / expect_urdf_sha256: fail unless the checkpoint is for this robot.
    require_integrity: refuse a checkpoint without digests (format version 1); a
    checkpoint with digests is always checked against them.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    metadata = read_metadata(path)
    missing = [k for k in _REQUIRED if k not in metadata]
    if metadata.get("format") != "rndf-checkpoint":
        raise CheckpointError(f"{path}: not an rndf checkpoint (format {metadata.get('format')!r})")
    version = metadata.get("format_version")
    if version == 1 and require_integrity:
        raise CheckpointError(
            f"{path}: checkpoint format version 1 has no integrity digests, so corruption cannot be "
            "detected; after checking where it came from, add them with "
            "rndf.checkpoint.seal_checkpoint(path)")
    if version not in (1, CHECKPOINT_FORMAT_VERSION):
        raise CheckpointError(
            f"{path}: checkpoint format version {version!r} is not supported "
            f"(this rndf reads versions 1 and {CHECKPOINT_FORMAT_VERSION}); upgrade rndf or re-export it")
    if missing:
        raise CheckpointError(f"{path}: metadata lacks {missing}")
    if metadata["units"] != {"length": "m", "angle": "rad"} or metadata["sign"] != "negative inside":
        raise CheckpointError(f"{path}: unsupported units/sign convention "
                              f"{metadata['units']} / {metadata['sign']!r}")
    try:
        config = NetworkConfig.from_dict(metadata["network"])
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: bad network config: {exc}") from exc
    robot = RobotInfo.from_dict(metadata["robot"])
    try:
        domain = None if metadata.get("domain") is None else Domain.from_dict(metadata["domain"])
    except ValueError as exc:
        raise CheckpointError(f"{path}: bad domain: {exc}") from exc
    try:
        raw_bounds = metadata.get("link_bounds")
        link_bounds = None if raw_bounds is None else LinkBounds.from_dict(raw_bounds)
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{path}: bad link_bounds: {exc}") from exc
    if link_bounds is not None and set(link_bounds.links) != set(robot.link_names):
        raise CheckpointError(f"{path}: link_bounds name links {sorted(link_bounds.links)}, the robot "
                              f"has {list(robot.link_names)}")
    if len(robot.joint_names) != config.n_joints or len(robot.link_names) != config.n_links:
        raise CheckpointError(
            f"{path}: the network takes {config.n_joints} joints and gives {config.n_links} links, "
            f"but the robot {robot.name!r} has {len(robot.joint_names)} joints and "
            f"{len(robot.link_names)} links")
    if expect_robot is not None and robot.name != expect_robot:
        raise CheckpointError(f"{path}: checkpoint is for robot {robot.name!r}, not {expect_robot!r}")
    if expect_urdf_sha256 is not None and robot.urdf_sha256 != expect_urdf_sha256:
        raise CheckpointError(f"{path}: checkpoint was trained on another URDF of {robot.name!r} "
                              f"(sha256 {robot.urdf_sha256[:12]}, expected {expect_urdf_sha256[:12]})")

    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: cannot read weights (truncated or corrupt?): {exc}") from exc
    network = build_network(config)
    expected = network.state_dict()
    if set(tensors) != set(expected):
        extra, absent = sorted(set(tensors) - set(expected)), sorted(set(expected) - set(tensors))
        raise CheckpointError(f"{path}: weights do not match a {config.arch} network "
                              f"(unexpected {extra[:5]}, missing {absent[:5]})")
    for name, tensor in tensors.items():
        if tensor.shape != expected[name].shape:
            raise CheckpointError(f"{path}: weight {name} has shape {tuple(tensor.shape)}, "
                                  f"expected {tuple(expected[name].shape)}")
        if not torch.isfinite(tensor).all():
            raise CheckpointError(f"{path}: weight {name} contains NaN or infinite values")
    network.load_state_dict(tensors)
    if count_parameters(network) != metadata["parameters"]:
        raise CheckpointError(f"{path}: metadata says {metadata['parameters']} parameters, "
                              f"the network has {count_parameters(network)}")
    if version != 1:  # last: a file that is consistent may still have been altered
        _check_integrity(path, tensors, metadata)
    network = network.to(device=device, dtype=dtype).eval()
    return Checkpoint(
        network=network,
        model_id=str(metadata["model_id"]),
        model_version=str(metadata["model_version"]),
        robot=robot,
        dataset=dict(metadata.get("dataset") or {}),
        training=dict(metadata.get("training") or {}),
        evaluation=dict(metadata.get("evaluation") or {}),
        domain=domain,
        link_bounds=link_bounds,
        created=str(metadata.get("created", "")),
        path=path,
    )


def record_evaluation(path: str | os.PathLike[str], evaluation: dict[str, Any]) -> None:
    """Replace the ``evaluation`` record in a checkpoint's metadata (atomically).

    The record is what the server reports as the model's accuracy; by convention its
    figures are in metres (keys ending in ``_m``), plus ``accuracy``, ``num_samples``
    and ``dataset`` (the evaluation set's manifest sha256).
    """
    _replace_metadata(path, "evaluation", evaluation)


def record_domain(path: str | os.PathLike[str], domain: Domain) -> None:
    """Set a checkpoint's ``domain`` (the box of its training points; see rndf.domain),
    atomically, for checkpoints trained before the trainer recorded it."""
    _replace_metadata(path, "domain", domain.to_dict())


def record_link_bounds(path: str | os.PathLike[str], bounds: LinkBounds) -> None:
    """Set a checkpoint's ``link_bounds`` (rndf.bounds), atomically; the weights are copied
    as they are."""
    _replace_metadata(path, "link_bounds", bounds.to_dict())


def seal_checkpoint(path: str | os.PathLike[str]) -> None:
    """Add integrity digests to a checkpoint of format version 1 (or renew them), in place,
    after validating everything else. Only for files whose origin you trust: the digests
    vouch for the file as it is now."""
    load_checkpoint(path, require_integrity=False)
    from safetensors.torch import load_file

    path = Path(path)
    _write(path, load_file(str(path)), read_metadata(path))


def _replace_metadata(path: str | os.PathLike[str], key: str, value: Any) -> None:
    from safetensors.torch import load_file

    path = Path(path)
    metadata = read_metadata(path)
    load_checkpoint(path)  # refuse to touch a checkpoint that does not validate
    metadata[key] = value
    _write(path, load_file(str(path)), metadata)
