"""Robot presets and resolution of mesh URIs in URDF files.

A preset names a URDF that ships inside an installed Python package, so that
nothing is downloaded at run time:

- ``iiwa``: KUKA LBR iiwa 14 R820 from ``pybullet`` (``pybullet_data/kuka_iiwa/model.urdf``),
  the geometry the reference RNDF release trained on.
- ``allegro``: the right Allegro hand from ``example-robot-data``.

Mesh references in a URDF are either paths relative to the URDF file, absolute
paths, ``file://`` URIs, or ``package://NAME/rest`` URIs; the latter are looked
up in a package map ``{NAME: directory}``.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "PRESETS",
    "Preset",
    "RobotAssetError",
    "resolve_mesh_uri",
    "resolve_preset",
]


class RobotAssetError(ValueError):
    """A robot's URDF or one of its meshes cannot be found or read."""


@dataclass(frozen=True)
class Preset:
    """Where a preset robot's files are and how to read them."""

    name: str
    urdf_path: Path
    # package:// NAME -> directory holding NAME's files
    package_map: Mapping[str, Path] = field(default_factory=dict)
    # which URDF geometry describes the robot's shape: "collision" or "visual"
    geometry: str = "collision"
    description: str = ""


def _package_dir(import_name: str, pip_name: str) -> Path:
    spec = importlib.util.find_spec(import_name)
    if spec is None or spec.origin is None:
        raise RobotAssetError(
            f"the package {pip_name!r} is not installed; install it with `pip install {pip_name}`"
        )
    return Path(spec.origin).parent


def _iiwa() -> Preset:
    data = _package_dir("pybullet_data", "pybullet")
    return Preset(
        name="iiwa",
        urdf_path=data / "kuka_iiwa" / "model.urdf",
        # The collision STL and visual OBJ meshes are the same triangles.
        geometry="collision",
        description="KUKA LBR iiwa 14 R820, 7 joints, 8 links (pybullet_data/kuka_iiwa)",
    )


def _distribution_file(dist_name: str, suffix: str) -> Path:
    try:
        files = importlib.metadata.files(dist_name) or []
    except importlib.metadata.PackageNotFoundError as exc:
        raise RobotAssetError(
            f"the package {dist_name!r} is not installed; install it with `pip install {dist_name}`"
        ) from exc
    for f in files:
        if str(f).replace("\\", "/").endswith(suffix):
            return Path(str(f.locate()))
    raise RobotAssetError(f"the package {dist_name!r} has no file ending in {suffix!r}")


def _allegro() -> Preset:
    urdf = _distribution_file(
        "example-robot-data", "robots/allegro_hand_description/urdf/allegro_right_hand.urdf"
    )
    # .../share/example-robot-data/robots/allegro_hand_description/urdf/x.urdf
    share_root = urdf.parents[3]
    return Preset(
        name="allegro",
        urdf_path=urdf,
        package_map={"example-robot-data": share_root},
        # The collision geometry is boxes and spheres; the visual STLs are the real shape.
        geometry="visual",
        description="Allegro hand (right), 16 joints (example-robot-data)",
    )


# Robots generated from the two above (rndf.arm_hand; scripts/generate_robot_urdfs.py writes
# them): the Allegro hand's chain models and the iiwa carrying the hand.
ROBOTS_DIR = Path(__file__).parent / "robots"


def _hand_package_map() -> dict[str, Path]:
    return dict(_allegro().package_map)


def _generated(name: str, file_name: str, description: str, *, arm: bool) -> Callable[[], Preset]:
    def make() -> Preset:
        package_map = _hand_package_map()
        if arm:
            # package://pybullet_data/kuka_iiwa/... -> site-packages/pybullet_data/kuka_iiwa/...
            package_map["pybullet_data"] = _package_dir("pybullet_data", "pybullet").parent
        return Preset(
            name=name,
            urdf_path=ROBOTS_DIR / file_name,
            package_map=package_map,
            # the hand's chain URDFs keep the Allegro's boxes as collision geometry; the system
            # URDF's hand collision geometry is its visual meshes, and the iiwa's is its meshes
            geometry="collision" if arm else "visual",
            description=description,
        )

    return make


PRESETS: dict[str, Callable[[], Preset]] = {
    "iiwa": _iiwa,
    "allegro": _allegro,
    "allegro-palm": _generated(
        "allegro-palm", "allegro_palm.urdf", "Allegro palm chain, no joints, 1 link", arm=False),
    "allegro-finger": _generated(
        "allegro-finger", "allegro_finger.urdf",
        "Allegro finger chain (index; middle and ring are the same), 4 joints, 5 links", arm=False),
    "allegro-thumb": _generated(
        "allegro-thumb", "allegro_thumb.urdf", "Allegro thumb chain, 4 joints, 5 links", arm=False),
    "iiwa-allegro": _generated(
        "iiwa-allegro", "iiwa_allegro.urdf",
        "KUKA iiwa with the Allegro hand on its flange, 23 joints, 29 links", arm=True),
}


def resolve_preset(name: str) -> Preset:
    """Return the preset called ``name``; the error lists the known presets."""
    try:
        make = PRESETS[name]
    except KeyError:
        known = ", ".join(sorted(PRESETS))
        raise RobotAssetError(
            f"unknown robot preset {name!r}; known presets: {known} (or give a URDF path)"
        ) from None
    return make()


def resolve_mesh_uri(uri: str, urdf_dir: Path, package_map: Mapping[str, Path]) -> Path:
    """Turn a URDF mesh ``filename`` into a path on disk; fail naming the file."""
    if uri.startswith("package://"):
        package, _, rest = uri[len("package://") :].partition("/")
        if package not in package_map:
            raise RobotAssetError(
                f"mesh {uri!r} refers to package {package!r}, which is not in the package map "
                f"(known: {sorted(package_map) or 'none'}); pass package_map={{{package!r}: DIR}}"
            )
        path = Path(package_map[package]) / package / rest
        if not path.exists():
            # Some trees are laid out as DIR/rest rather than DIR/NAME/rest.
            alternative = Path(package_map[package]) / rest
            path = alternative if alternative.exists() else path
    elif uri.startswith("file://"):
        path = Path(uri[len("file://") :])
    else:
        path = Path(uri)
        if not path.is_absolute():
            path = urdf_dir / path
    if not path.is_file():
        raise RobotAssetError(f"mesh file not found: {path} (from {uri!r} in the URDF)")
    return path
