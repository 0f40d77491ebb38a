"""Checks of our kinematics and ground truth against independent implementations.

- Forward kinematics against PyBullet's own (``getLinkState``).
- Link signed distances against trimesh (sign and distance) and python-fcl's exact
  BVH mesh distance (distance, for outside points), with links posed by PyBullet's
  kinematics, so the whole pipeline (FK, frame change, distance, sign) is checked.

Run as ``rndf-train check-gt --robot iiwa``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import numpy as np
import torch

from rndf.robot import RobotDescription
from rndf_training.ground_truth import RobotDistanceField

__all__ = ["pybullet_link_poses", "run_checks"]

FK_TOLERANCE_M = 1e-6
FCL_TOLERANCE_M = 1e-6
SIGN_MARGIN_M = 1e-3


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """PyBullet prints from C; silence file descriptor 1 while it loads."""
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _pose(position, quaternion_xyzw) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    T[:3, 3] = position
    return T


def pybullet_link_poses(robot: RobotDescription, q: np.ndarray) -> np.ndarray:
    """PyBullet's forward kinematics: q (B, m) -> T_base_link (B, L, 4, 4) float64."""
    import pybullet as pb

    if robot.urdf_path is None:
        raise ValueError("the PyBullet check needs a robot loaded from a URDF file")
    import tempfile

    from rndf.assembly import write_resolved_urdf
    from rndf.assets import PRESETS

    with _quiet_stdout():
        client = pb.connect(pb.DIRECT)
    scratch = tempfile.TemporaryDirectory()
    try:
        urdf_path = robot.urdf_path
        if "package://" in robot.urdf_text and robot.name in PRESETS:  # PyBullet reads no package map
            urdf_path = write_resolved_urdf(robot.name, scratch.name)
        with _quiet_stdout():
            body = pb.loadURDF(str(urdf_path), useFixedBase=True, physicsClientId=client)
        joint_index, link_index = {}, {}
        for j in range(pb.getNumJoints(body, physicsClientId=client)):
            info = pb.getJointInfo(body, j, physicsClientId=client)
            joint_index[info[1].decode()] = j
            link_index[info[12].decode()] = j
        base_name = pb.getBodyInfo(body, physicsClientId=client)[0].decode()
        # PyBullet's base pose is its inertial frame; the URDF link frame is that times
        # the inverse of the base's local inertial frame.
        dyn = pb.getDynamicsInfo(body, -1, physicsClientId=client)
        T_inertial = _pose(dyn[3], dyn[4])
        out = np.empty((len(q), robot.n_links, 4, 4))
        for b, config in enumerate(q):
            for name, value in zip(robot.joint_names, config):
                pb.resetJointState(body, joint_index[name], float(value), physicsClientId=client)
            position, orientation = pb.getBasePositionAndOrientation(body, physicsClientId=client)
            T_world_base = _pose(position, orientation) @ np.linalg.inv(T_inertial)
            T_base_world = np.linalg.inv(T_world_base)
            for i, link in enumerate(robot.link_names):
                if link == base_name:
                    out[b, i] = np.eye(4)
                    continue
                state = pb.getLinkState(body, link_index[link], computeForwardKinematics=True,
                                        physicsClientId=client)
                out[b, i] = T_base_world @ _pose(state[4], state[5])
        return out
    finally:
        pb.disconnect(physicsClientId=client)
        scratch.cleanup()


def check_fk(robot: RobotDescription, n_configs: int, rng: np.random.Generator) -> dict:
    q = robot.sample_q(n_configs, rng)
    ours = robot.forward_kinematics(torch.from_numpy(q)).numpy()
    theirs = pybullet_link_poses(robot, q)
    position_error = np.linalg.norm(ours[..., :3, 3] - theirs[..., :3, 3], axis=-1)
    rotation_error = np.abs(ours[..., :3, :3] - theirs[..., :3, :3]).max(axis=(-1, -2))
    return {
        "configs": n_configs,
        "max_position_error_m": float(position_error.max()),
        "max_rotation_entry_error": float(rotation_error.max()),
        "passed": bool(position_error.max() < FK_TOLERANCE_M and rotation_error.max() < 1e-6),
    }


def _check_points(robot: RobotDescription, T: np.ndarray, n_points: int,
                  rng: np.random.Generator) -> np.ndarray:
    """(C, n_points, 3) base-frame points: near each link's surface, in and around its box."""
    import trimesh

    C = T.shape[0]
    out = np.empty((C, n_points, 3))
    per_link = np.array_split(np.arange(n_points), robot.n_links)
    for link, cols in enumerate(per_link):
        mesh = robot.meshes[link].to_trimesh()
        n = len(cols)
        lo, hi = robot.meshes[link].bounds
        surface, faces = trimesh.sample.sample_surface(mesh, C * n, seed=int(rng.integers(2**31)))
        surface += rng.uniform(-0.03, 0.03, (C * n, 1)) * mesh.face_normals[faces]
        boxed = rng.uniform(lo - 0.1, hi + 0.1, (C * n, 3))
        local = np.where(rng.random((C * n, 1)) < 0.6, surface, boxed).reshape(C, n, 3)
        out[:, cols] = np.einsum("cij,cnj->cni", T[:, link, :3, :3], local) + T[:, link, None, :3, 3]
    return out


def check_ground_truth(robot: RobotDescription, n_configs: int, n_points: int,
                       rng: np.random.Generator) -> dict:
    import fcl
    import igl
    import trimesh

    q = robot.sample_q(n_configs, rng)
    T_pb = pybullet_link_poses(robot, q)  # independent FK poses the reference meshes
    points = _check_points(robot, T_pb, n_points, rng)
    ours = RobotDistanceField(robot).signed_distances(q, points)  # (C, P, L)

    rows = []
    for link, mesh in enumerate(robot.meshes):
        tm = mesh.to_trimesh()
        bvh = fcl.BVHModel()
        bvh.beginModel(len(mesh.vertices), len(mesh.faces))
        bvh.addSubModel(mesh.vertices, mesh.faces.astype(np.int32))
        bvh.endModel()
        link_obj = fcl.CollisionObject(bvh, fcl.Transform())
        # Reference points: in this link's frame (posed by PyBullet's kinematics).
        R, t = T_pb[:, link, :3, :3], T_pb[:, link, :3, 3]
        local = np.einsum("cji,cnj->cni", R, points - t[:, None, :]).reshape(-1, 3)
        d = ours[:, :, link].reshape(-1)
        # Only points within 0.2 m of the link: farther ones say little and cost much.
        near = np.abs(d) < 0.2
        local, d = local[near], d[near]
        trimesh_sd = -trimesh.proximity.signed_distance(tm, local)  # trimesh: positive inside
        decided = np.abs(d) > SIGN_MARGIN_M
        sign_agree = np.mean(np.sign(d[decided]) == np.sign(trimesh_sd[decided]))
        # Arbitrate every disagreement with libigl's exact (not fast) winding number:
        # trimesh's ray-based containment is unreliable on meshes with holes.
        disagree = np.flatnonzero(decided & (np.sign(d) != np.sign(trimesh_sd)))
        exact_inside = igl.winding_number(mesh.vertices, mesh.faces, local[disagree]) > 0.5
        ours_wrong = int(np.sum(exact_inside != (d[disagree] < 0)))
        radius = 1e-9
        outside = np.flatnonzero(d > 0)
        fcl_error = np.zeros(len(outside))
        request, sphere = fcl.DistanceRequest(), fcl.Sphere(radius)
        for k, i in enumerate(outside):
            result = fcl.DistanceResult()
            point = fcl.CollisionObject(sphere, fcl.Transform(local[i]))
            fcl_d = fcl.distance(point, link_obj, request, result) + radius
            fcl_error[k] = abs(fcl_d - d[i])
        rows.append({
            "link": mesh.link,
            "points": int(near.sum()),
            "inside": int((d < 0).sum()),
            "sign_agreement_trimesh": float(sign_agree),
            "sign_disagreements_trimesh": len(disagree),
            "disagreements_where_exact_winding_number_sides_with_trimesh": ours_wrong,
            "max_abs_diff_trimesh_m": float(np.abs(np.abs(d) - np.abs(trimesh_sd)).max()),
            "sign_disagreements_within_1mm": int(
                ((np.sign(d) != np.sign(trimesh_sd)) & ~decided).sum()),
            "outside_points_fcl": len(outside),
            "max_abs_diff_fcl_m": float(fcl_error.max()) if len(fcl_error) else 0.0,
        })
    passed = all(r["disagreements_where_exact_winding_number_sides_with_trimesh"] == 0
                 and r["max_abs_diff_fcl_m"] < FCL_TOLERANCE_M for r in rows)
    return {"configs": n_configs, "points_per_config": n_points, "links": rows, "passed": passed}


def run_checks(robot_name: str, package_map: dict, geometry: str | None, *, n_configs: int,
               n_points: int, seed: int, fk_configs: int) -> dict:
    robot = RobotDescription.load(robot_name, package_map=package_map, geometry=geometry)
    rng = np.random.default_rng(seed)
    fk = check_fk(robot, fk_configs, rng)
    gt = check_ground_truth(robot, n_configs, n_points, rng)
    lines = [
        f"# Reference checks: {robot.name}",
        "",
        f"FK vs PyBullet on {fk['configs']} random configurations: max position error "
        f"{fk['max_position_error_m']:.2e} m, max rotation-matrix entry error "
        f"{fk['max_rotation_entry_error']:.2e} ({'pass' if fk['passed'] else 'FAIL'})",
        "",
        f"Ground truth on {gt['configs']} configurations x {gt['points_per_config']} points "
        "(links posed by PyBullet; points within 0.2 m of each link):",
        "",
        "| link | points | inside | sign = trimesh (abs d > 1 mm) | disagreements: trimesh wrong "
        "/ ours wrong (exact winding number) | max diff trimesh (mm) | outside pts | max diff fcl (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    def wrong(r: dict) -> int:
        return r["disagreements_where_exact_winding_number_sides_with_trimesh"]

    for r in gt["links"]:
        lines.append(
            f"| {r['link']} | {r['points']} | {r['inside']} | {100 * r['sign_agreement_trimesh']:.3f} % "
            f"| {r['sign_disagreements_trimesh'] - wrong(r)} / {wrong(r)} "
            f"| {1e3 * r['max_abs_diff_trimesh_m']:.3f} | {r['outside_points_fcl']} "
            f"| {r['max_abs_diff_fcl_m']:.1e} |"
        )
    passed = fk["passed"] and gt["passed"]
    lines += ["", f"overall: {'pass' if passed else 'FAIL'}"]
    return {"robot": robot.name, "fk": fk, "ground_truth": gt, "passed": passed,
            "markdown": "\n".join(lines)}
