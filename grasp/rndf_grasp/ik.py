"""Initial arm poses: damped least-squares inverse kinematics on the palm's pose, with the
backend's link poses and Jacobians (the model's own kinematics when the backend is the
service), batched over the candidate approaches (one ForwardKinematics call per step).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from rndf_grasp.backend import Backend

__all__ = ["PalmTarget", "approach_targets", "lift_configuration", "solve_palm_ik"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PalmTarget:
    """A wanted palm pose: rotation (3, 3) palm -> base, position (3,)."""

    rotation: np.ndarray
    position: np.ndarray
    label: str


def _frame(normal: np.ndarray, finger: np.ndarray) -> np.ndarray:
    """Palm rotation whose +x is ``normal`` and +z is ``finger`` (made orthogonal)."""
    x = normal / np.linalg.norm(normal)
    z = finger - (finger @ x) * x
    z /= np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def approach_targets(centre: np.ndarray, offset: np.ndarray, *, side_only: bool = False) -> list[PalmTarget]:
    """Palm poses that put the object's centre at ``offset`` (palm frame): from above with
    the fingers along and across the direction from the arm's base, from the side facing
    away from the base, and at 45 degrees between."""
    radial = np.array([centre[0], centre[1], 0.0])
    radial = radial / max(np.linalg.norm(radial), 1e-9)
    tangent = np.array([-radial[1], radial[0], 0.0])
    down, up = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    diagonal = (radial + down) / math.sqrt(2)
    candidates = [
        (radial, tangent, "side, fingers across"),
        (radial, -tangent, "side, fingers across (mirrored)"),
        (radial, up, "side, fingers up"),
        (diagonal, tangent, "diagonal"),
    ]
    if not side_only:
        candidates = [
            (down, radial, "top, fingers out"),
            (down, tangent, "top, fingers across"),
            (diagonal, tangent, "diagonal"),
            (radial, tangent, "side, fingers across"),
            (down, -tangent, "top, fingers across (mirrored)"),
            (diagonal, -tangent, "diagonal (mirrored)"),
        ]
    targets = []
    for normal, finger, label in candidates:
        R = _frame(normal, finger)
        targets.append(PalmTarget(R, centre - R @ offset, label))
    return targets


def _pose_error(pose: np.ndarray, target: PalmTarget) -> np.ndarray:
    """(6,) position error and rotation error (sum of axis cross products / 2)."""
    R = pose[:3, :3]
    rotation = 0.5 * sum(np.cross(R[:, i], target.rotation[:, i]) for i in range(3))
    return np.concatenate([target.position - pose[:3, 3], rotation])


def solve_palm_ik(
    backend: Backend,
    targets: list[PalmTarget],
    q_start: np.ndarray,
    *,
    palm_index: int,
    n_arm: int = 7,
    iterations: int = 80,
    damping: float = 0.05,
    max_step: float = 0.25,
    rotation_weight: float = 0.2,
    position_weight: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Arm joints (the first ``n_arm``) for each target from ``q_start`` (m,), the hand's
    joints kept. ``rotation_weight``: metres per radian of orientation error (0.2: 1 rad
    weighs as 20 cm); ``position_weight`` per base axis. Returns q (T, m) and the residual
    position errors (T,) metres (weighted)."""
    q = np.repeat(np.asarray(q_start, np.float64)[None], len(targets), axis=0)
    lower, upper = backend.lower[:n_arm], backend.upper[:n_arm]
    margin = 0.01 * (upper - lower)
    errors = np.full(len(targets), np.inf)
    weights = np.concatenate([position_weight, np.full(3, rotation_weight)])  # (6,)
    for _ in range(iterations):
        poses, jac = backend.kinematics_batch(q)  # (T, L, 4, 4), (T, L, 6, m)
        done = True
        for t, target in enumerate(targets):
            e = _pose_error(poses[t, palm_index], target) * weights
            errors[t] = np.linalg.norm(e[:3])
            if errors[t] < 0.003 and np.linalg.norm(e[3:]) < 0.05 * rotation_weight:
                continue
            done = False
            J = jac[t, palm_index, :, :n_arm] * weights[:, None]  # (6, n_arm)
            # joints held at a limit that the step would push beyond are taken out of J, and
            # the step solved again with the others (so a limit does not stall the solve)
            free = np.ones(n_arm, dtype=bool)
            for _ in range(n_arm):
                Jf = J * free
                step = Jf.T @ np.linalg.solve(Jf @ Jf.T + damping**2 * np.eye(6), e)
                blocked = free & (
                    ((q[t, :n_arm] <= lower + margin + 1e-9) & (step < 0))
                    | ((q[t, :n_arm] >= upper - margin - 1e-9) & (step > 0))
                )
                if not blocked.any():
                    break
                free &= ~blocked
            step *= min(1.0, max_step / max(np.abs(step).max(), 1e-12))
            q[t, :n_arm] = np.clip(q[t, :n_arm] + step, lower + margin, upper - margin)
        if done:
            break
    poses, _ = backend.kinematics_batch(q)
    errors = np.array(
        [np.linalg.norm(_pose_error(poses[t, palm_index], target)[:3]) for t, target in enumerate(targets)]
    )
    return q, errors


def lift_configuration(
    backend: Backend, q: np.ndarray, *, palm_index: int, height: float = 0.10
) -> np.ndarray:
    """q with the arm moved so that the palm rises ``height`` metres. Its horizontal place
    and orientation are kept where the joint limits allow, weighed lightly: near the base a
    low palm may need to move out a little to rise."""
    poses, _ = backend.kinematics_batch(np.asarray(q, np.float64)[None])
    palm = poses[0, palm_index]
    target = PalmTarget(palm[:3, :3], palm[:3, 3] + np.array([0.0, 0.0, height]), "lift")
    lifted, _ = solve_palm_ik(
        backend, [target], q, palm_index=palm_index, rotation_weight=0.03, position_weight=(0.2, 0.2, 1.0)
    )
    return lifted[0]
