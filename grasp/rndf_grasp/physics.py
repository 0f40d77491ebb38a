"""The physics check of a planned grasp in PyBullet (headless), and its pictures.

The arm with the hand (rndf/robots/iiwa_allegro.urdf, meshes resolved to absolute paths),
the object (mass from the scene; a mesh object is its convex hull in PyBullet, its centre of
mass the hull's), the
obstacles and the table (static). Steps, at 240 Hz:

1. without gravity, the joints are set to the planned q and driven there by position
   control, the contact fingers' flexion joints to q + ``squeeze`` (a power grasp's 1 rad,
   capped at the joint limits: the fingers close until the object stops them; a wrap's
   and a pinch's 0.15 rad), the hand's motors
   limited to ``grip_torque`` (default 0.7 N m, about an Allegro joint's rated torque), for
   ``settle_s`` (1 s) (`PhysicsProtocol`);
2. gravity on, 0.25 s to settle;
3. the arm lifts the palm 10 cm over 1 s (arm joint targets interpolated to an IK pose
   computed by the caller), the hand's targets kept;
4. held if, for the next 2 s, the object stays within 2 cm of a hand link at every check
   (every 0.1 s).

Friction: the object's lateral friction is 1.0 and the robot's links keep ``mu`` (Bullet
multiplies the two), so contacts see the planner's mu.
"""

from __future__ import annotations

import logging
import math
import struct
import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rndf_grasp.hand import ARM_JOINTS, FINGER_FIRST_JOINT, FINGER_LINKS, HAND_LINKS
from rndf_grasp.scene import Scene, Shape

__all__ = [
    "DEFAULT_PROTOCOL",
    "PhysicsProtocol",
    "PhysicsResult",
    "physics_check",
    "render_png",
    "robot_urdf_path",
]

logger = logging.getLogger(__name__)

HZ = 240
HOLD_DISTANCE_M = 0.02
LIFT_M = 0.10
ARM_TORQUE_NM = 300.0
_URDF_CACHE: dict[str, Path] = {}


# how far past the plan the contact fingers are driven, by grasp type: a power grasp closes
# until the object stops the fingers; a wrap (the hand is one part of an arm's hug) and a
# pinch (two fingertips) press a little further than planned
SQUEEZE_RAD = {"power": 1.0, "wrap": 0.15, "pinch": 0.15}


@dataclass(frozen=True)
class PhysicsProtocol:
    """How the hand closes (step 1). Until 21 December 2026 it was 0.15 rad for every
    type, 3 N m and 0.5 s: a power grasp's fingers that touched a side of the object slid
    along it and stopped short of pressing (docs/grasp/README.md compares the protocols on
    the same plans; ``rndf-grasp replay`` runs any of them)."""

    squeeze: float | None = None  # rad past the plan; None: `SQUEEZE_RAD` of the grasp type
    grip_torque: float = 0.7  # N m, the hand motors' limit while closing and holding
    settle_s: float = 1.0  # the closing, before gravity

    def squeeze_for(self, grasp_type: str) -> float:
        return SQUEEZE_RAD[grasp_type] if self.squeeze is None else self.squeeze


DEFAULT_PROTOCOL = PhysicsProtocol()


@dataclass(frozen=True)
class PhysicsResult:
    held: bool
    lift: float  # how far the object rose, m
    max_gap: float  # largest object-hand gap during the hold, m


def robot_urdf_path() -> Path:
    """The iiwa + Allegro URDF with absolute mesh paths (written once per process)."""
    if "robot" not in _URDF_CACHE:
        from rndf.assembly import resolve_mesh_paths
        from rndf.assets import resolve_preset

        preset = resolve_preset("iiwa-allegro")
        text = resolve_mesh_paths(preset.urdf_path.read_text(), preset.package_map, preset.urdf_path.parent)
        path = Path(tempfile.mkdtemp(prefix="rndf-grasp-")) / "iiwa_allegro_abs.urdf"
        path.write_text(text)
        _URDF_CACHE["robot"] = path
    return _URDF_CACHE["robot"]


def _quaternion(R: np.ndarray) -> list[float]:
    """(x, y, z, w) of a rotation matrix."""
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    return [float(x), float(y), float(z), float(w)]


def hull_centroid(vertices: np.ndarray) -> np.ndarray:
    """(3,) the centre of mass of the convex hull of ``vertices`` (N, 3) at uniform density
    (the solid PyBullet makes of a mesh)."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(vertices)
    inside = vertices[hull.vertices].mean(axis=0)
    corners = vertices[hull.simplices]  # (F, 3, 3): each facet with the inside point, a tetrahedron
    volume = np.abs(
        np.einsum(
            "ij,ij->i", corners[:, 0] - inside, np.cross(corners[:, 1] - inside, corners[:, 2] - inside)
        )
    )
    centres = (corners.sum(axis=1) + inside) / 4.0  # (F, 3)
    return (volume[:, None] * centres).sum(axis=0) / volume.sum()


def _body(p, shape: Shape, *, mass: float, color: list[float], friction: float) -> int:
    """A rigid body of ``shape``. A mesh's body frame is put at its convex hull's centre of
    mass (PyBullet puts the centre of mass at the body frame: a mesh file's own origin can
    lie centimetres outside the object, e.g. pybullet_data's lego brick and teddy, which
    made a lopsided body that tipped out of any grasp)."""
    position = shape.pose[:3, 3]
    if shape.shape == "sphere":
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=shape.radius)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=shape.radius, rgbaColor=color)
    elif shape.shape == "box":
        half = (0.5 * shape.size).tolist()
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=color)
    elif shape.shape == "cylinder":
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=shape.radius, height=shape.height)
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=shape.radius, length=shape.height, rgbaColor=color)
    else:
        assert shape.local_mesh is not None
        centre = hull_centroid(shape.local_mesh.vertices)
        vertices = (shape.local_mesh.vertices - centre).tolist()
        col = p.createCollisionShape(p.GEOM_MESH, vertices=vertices)  # its convex hull
        vis = p.createVisualShape(
            p.GEOM_MESH, vertices=vertices, indices=shape.local_mesh.faces.ravel().tolist(), rgbaColor=color
        )
        position = shape.pose[:3, :3] @ centre + shape.pose[:3, 3]
    body = p.createMultiBody(
        baseMass=mass,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=position.tolist(),
        baseOrientation=_quaternion(shape.pose[:3, :3]),
    )
    p.changeDynamics(body, -1, lateralFriction=friction)
    return body


class _World:
    """A PyBullet world of one scene and the robot."""

    def __init__(self, scene: Scene, mu: float) -> None:
        import pybullet
        from pybullet_utils import bullet_client

        self.p = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        p = self.p
        p.setTimeStep(1.0 / HZ)
        self.robot = p.loadURDF(str(robot_urdf_path()), useFixedBase=True)  # no self-collision
        self.joints: dict[str, int] = {}
        self.links: dict[str, int] = {}
        for j in range(p.getNumJoints(self.robot)):
            info = p.getJointInfo(self.robot, j)
            if info[2] != p.JOINT_FIXED:
                self.joints[info[1].decode()] = j
            self.links[info[12].decode()] = j
            # the hand's URDF joint damping (8 N m s/rad on links of ~1e-5 kg m^2) makes the
            # integration blow up at 240 Hz; the motors' position control damps instead
            p.changeDynamics(
                self.robot, j, lateralFriction=mu, jointDamping=0.0, linearDamping=0.0, angularDamping=0.0
            )
        self.object = _body(p, scene.object, mass=scene.object.mass, color=[0.9, 0.6, 0.1, 1], friction=1.0)
        self.obstacles = [
            _body(p, s, mass=0.0, color=[0.5, 0.5, 0.6, 1], friction=1.0) for s in scene.obstacles
        ]
        if scene.table is not None:
            t = scene.table
            half = [0.5 * t.size[0], 0.5 * t.size[1], 0.02]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.75, 0.7, 0.6, 1])
            self.table = p.createMultiBody(0, col, vis, [t.center[0], t.center[1], t.height - 0.02])
        self.hand_links = [self.links[name] for name in HAND_LINKS if name in self.links]

    def set_q(self, names: tuple[str, ...], q: np.ndarray) -> None:
        for name, value in zip(names, q):
            self.p.resetJointState(self.robot, self.joints[name], float(value))

    def drive(self, names: tuple[str, ...], q: np.ndarray, grip_torque: float) -> None:
        p = self.p
        for i, (name, value) in enumerate(zip(names, q)):
            force = ARM_TORQUE_NM if i < ARM_JOINTS else grip_torque
            p.setJointMotorControl2(
                self.robot,
                self.joints[name],
                p.POSITION_CONTROL,
                float(value),
                force=force,
                positionGain=0.3 if i < ARM_JOINTS else 0.5,
            )

    def hand_gap(self) -> float:
        best = np.inf
        for link in self.hand_links:
            points = self.p.getClosestPoints(self.robot, self.object, HOLD_DISTANCE_M * 5, linkIndexA=link)
            if points:
                best = min(best, min(pt[8] for pt in points))
        return float(best)

    def object_z(self) -> float:
        return float(self.p.getBasePositionAndOrientation(self.object)[0][2])

    def close(self) -> None:
        self.p.disconnect()


def squeezed(q: np.ndarray, grasp_type: str, upper: np.ndarray, squeeze: float) -> np.ndarray:
    """q with the contact fingers' flexion joints closed by ``squeeze`` rad (within limits)."""
    out = np.array(q, dtype=np.float64)
    fingers = ("index", "thumb") if grasp_type == "pinch" else tuple(FINGER_LINKS)
    for finger in fingers:
        for k in (1, 2, 3):
            j = ARM_JOINTS + FINGER_FIRST_JOINT[finger] + k
            out[j] = min(out[j] + squeeze, upper[j])
    return out


def physics_check(
    scene: Scene,
    grasp_type: str,
    q: np.ndarray,
    q_lift: np.ndarray,
    joint_names: tuple[str, ...],
    upper: np.ndarray,
    *,
    mu: float = 0.5,
    protocol: PhysicsProtocol = DEFAULT_PROTOCOL,
) -> PhysicsResult:
    """Whether the hand at ``q`` holds the object while the arm goes to ``q_lift`` (palm 10 cm
    up), the hand closed as ``protocol`` says."""
    world = _World(scene, mu)
    try:
        p = world.p
        p.setGravity(0, 0, 0)
        world.set_q(joint_names, q)
        target = squeezed(q, grasp_type, upper, protocol.squeeze_for(grasp_type))
        world.drive(joint_names, target, protocol.grip_torque)
        for _ in range(round(HZ * protocol.settle_s)):
            p.stepSimulation()
        p.setGravity(0, 0, -9.81)
        for _ in range(HZ // 4):
            p.stepSimulation()
        z0 = world.object_z()
        steps = HZ
        for i in range(1, steps + 1):
            blend = i / steps
            arm = (1 - blend) * target[:ARM_JOINTS] + blend * q_lift[:ARM_JOINTS]
            world.drive(joint_names, np.concatenate([arm, target[ARM_JOINTS:]]), protocol.grip_torque)
            p.stepSimulation()
        gaps = []
        for i in range(2 * HZ):
            p.stepSimulation()
            if i % (HZ // 10) == 0:
                gaps.append(world.hand_gap())
        max_gap = float(max(gaps))
        return PhysicsResult(held=max_gap <= HOLD_DISTANCE_M, lift=world.object_z() - z0, max_gap=max_gap)
    finally:
        world.close()


def _png(path: Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image as PNG (zlib, no image library needed)."""
    height, width, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[row].tobytes() for row in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def render_png(
    scene: Scene,
    q: np.ndarray,
    joint_names: tuple[str, ...],
    path: Path,
    *,
    size: tuple[int, int] = (640, 480),
    distance: float = 0.6,
    yaw: float | None = None,
    pitch: float = -30.0,
) -> None:
    """A picture of the robot at ``q`` in the scene (PyBullet's TinyRenderer, headless),
    looking at the object from its side (``yaw`` None: square to the direction from the
    arm's base, so that the arm does not hide the hand)."""
    world = _World(scene, 0.5)
    try:
        p = world.p
        world.set_q(joint_names, q)
        target = scene.object.centre.tolist()
        if yaw is None:
            yaw = math.degrees(math.atan2(target[1], target[0])) + 90.0
        view = p.computeViewMatrixFromYawPitchRoll(target, distance, yaw, pitch, 0, 2)
        projection = p.computeProjectionMatrixFOV(50, size[0] / size[1], 0.02, 5.0)
        _, _, rgba, _, _ = p.getCameraImage(size[0], size[1], view, projection, renderer=p.ER_TINY_RENDERER)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(size[1], size[0], 4)[..., :3]
        path.parent.mkdir(parents=True, exist_ok=True)
        _png(path, np.ascontiguousarray(rgb))
    finally:
        world.close()
