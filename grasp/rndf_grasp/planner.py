"""The whole-body grasp planner: the RNDF paper's formulation solved with SLSQP.

With d_c the signed distances of the contact links L_c to the object's surface points:

    minimise   lambda1 * max(ReLU(d_c)) + lambda2 * max(ReLU(-d_c - d_p))
    subject to d(link, obstacles) >= d_min   for every link (obstacles and the table)
               d(link, object)    >= 0       for every free link (not in L_c)
               z(link origin)     >= h       for every link above the table top (height h)
                                             at q = 0: the table as a half-space
               lower <= q <= upper           (joint limits as bounds)

The first term pulls the contact link farthest from the surface onto it, the second pushes
the deepest one out beyond the allowed penetration d_p. SLSQP needs a smooth objective, so
each max(ReLU(x_1..x_n)) = max(0, x_1, .., x_n) is replaced by the log-sum-exp smooth
maximum over {0, x_1, .., x_n} with temperature tau (metres): tau * log(sum exp(x / tau)),
which is within tau * log(n + 1) above the max and whose gradient is the softmax-weighted
mix of the contact links' dd/dq. The constraints take each link's distance to its closest
cloud point and that point's dd/dq from the backend (the service's Jacobians), and the link
origins' heights and their Jacobians from its forward kinematics. Each restart
starts from a damped least-squares IK pose that puts the palm at the object; the best
feasible result wins (the lowest objective among those that meet every constraint).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from rndf_grasp.backend import Backend
from rndf_grasp.closure import ClosureResult, antipodal, force_closure
from rndf_grasp.errors import OutOfReach
from rndf_grasp.hand import (
    ARM_JOINTS,
    FINGER_FIRST_JOINT,
    FINGER_LINKS,
    PALM,
    contact_links,
    object_offset,
    preshape,
)
from rndf_grasp.ik import approach_targets, solve_palm_ik
from rndf_grasp.meshes import farthest_points, interior_points, sample_surface
from rndf_grasp.scene import Scene

__all__ = ["PlanResult", "PlannerConfig", "PlanningProblem", "plan_grasp", "smooth_max"]

logger = logging.getLogger(__name__)

SHOULDER = np.array([0.0, 0.0, 0.36])  # the iiwa's joint 2, base frame
REACH_M = 1.05  # shoulder to the palm's grasp point at full stretch, with margin


@dataclass(frozen=True)
class PlannerConfig:
    lambda1: float = 1.0
    lambda2: float = 4.0  # penetration weighs more than a gap: a link sunk in the object is worse
    penetration_allowance: float = 0.003  # d_p, m
    obstacle_clearance: float = 0.01  # d_min, m
    free_clearance: float = 0.005  # free links from the object, m, at least (`PlanningProblem`)
    tau: float = 0.002  # smooth max temperature, m
    restarts: int = 6  # at most (one per IK start); the next only after a miss (`good_enough`)
    max_iterations: int = 40
    ftol: float = 1e-4  # SLSQP's tolerance on the objective (centimetres)
    object_points: int = 300
    interior_points: int = 200
    obstacle_points: int = 80  # per obstacle shape
    table_spacing: float = 0.02  # m
    table_radius: float = 0.3  # table points within this of the object, m
    active_radius: float = 0.2  # obstacle points SLSQP sees: this near the robot at its start, m
    contact_tolerance: float = 0.005  # a contact link within this of the surface is in contact
    mu: float = 0.5
    good_epsilon: float = 0.05  # Q1 of a restart that ends the search (power, wrap)
    closing_steps: int = 3  # finger-closing steps after SLSQP (`close_hand`)
    closing_target: float = 0.0005  # m from the surface where a closed finger's first link stops
    closing_max_step: float = 0.4  # rad per closing step
    seed: int = 0


def smooth_max(x: np.ndarray, tau: float) -> tuple[float, np.ndarray]:
    """tau * log(exp(0) + sum exp(x / tau)) and its gradient in x (softmax weights)."""
    z = np.concatenate([[0.0], np.asarray(x, np.float64)]) / tau
    top = z.max()
    w = np.exp(z - top)
    total = w.sum()
    return float(tau * (top + math.log(total))), (w / total)[1:]


@dataclass
class PlanningProblem:
    """A scene turned into point clouds, and the link sets of one grasp type."""

    grasp_type: str
    object_points: np.ndarray  # (N, 3)
    object_normals: np.ndarray  # (N, 3)
    object_interior: np.ndarray  # (I, 3) points inside the object
    obstacle_points: np.ndarray  # (M, 3): obstacles, given points, the table patch
    contact: np.ndarray  # (C,) link indices
    free: np.ndarray  # (F,) link indices
    centre: np.ndarray  # (3,)
    radius: float  # half the object's largest extent
    table_height: float | None = None  # the table top's z, m (None: no table)
    # how far every free link keeps from the object's points, m: the configured clearance,
    # or half the points' spacing where that is more (a link nearer than that to every
    # point can reach between them into the object: wrap-0-002 put an arm link 0.7 mm into
    # a 20 cm object sampled 2 cm apart, 5 mm from its nearest point)
    free_clearance: float = 0.005
    _above_table: np.ndarray | None = field(default=None, repr=False)  # `links_above_table`, once

    def links_above_table(self, backend: Backend) -> np.ndarray:
        """(A,) the links whose origins lie above the table top at q = 0 (clipped to the
        limits): the ones the table's half-space constraint holds above it. One kinematics
        call per problem, however many evaluations it has."""
        if self._above_table is None:
            self._above_table = np.zeros(0, dtype=np.int64)
            if self.table_height is not None:
                rest_q = np.clip(np.zeros(len(backend.lower)), backend.lower, backend.upper)
                rest, _ = backend.kinematics(rest_q)
                self._above_table = np.flatnonzero(rest[:, 2, 3] > self.table_height + 1e-6)
        return self._above_table

    @classmethod
    def build(
        cls, scene: Scene, grasp_type: str, link_names: tuple[str, ...], config: PlannerConfig
    ) -> PlanningProblem:
        rng = np.random.default_rng(config.seed)
        mesh = scene.object.mesh()
        points, normals = sample_surface(mesh, config.object_points, rng)
        clouds = [sample_surface(s.mesh(), config.obstacle_points, rng)[0] for s in scene.obstacles]
        clouds.append(scene.obstacle_points)
        low, high = mesh.bounds
        centre = 0.5 * (low + high)
        if scene.table is not None:
            clouds.append(table_points(scene, centre, config))
        obstacle_points = np.concatenate(clouds) if clouds else np.zeros((0, 3))
        names = list(link_names)
        contact = np.array([names.index(n) for n in contact_links(grasp_type)])
        free = np.array([i for i in range(len(names)) if i not in set(contact)])
        interior = interior_points(points, normals)
        if len(interior) > config.interior_points:  # evenly thinned, as the surface
            interior = interior[farthest_points(interior, config.interior_points, rng)]
        radius = 0.5 * float((high - low).max())
        table_height = None if scene.table is None else float(scene.table.height)
        spacing = math.sqrt(float(mesh.face_areas_normals()[0].sum()) / len(points))
        free_clearance = max(config.free_clearance, 0.5 * spacing)
        return cls(grasp_type, points, normals, interior, obstacle_points, contact, free, centre, radius,
                   table_height, free_clearance)


def _grid(centre: np.ndarray, half: np.ndarray, spacing: float) -> np.ndarray:
    """(K, 2) a grid of ``spacing`` over the rectangle centre +- half."""
    gx, gy = np.meshgrid(
        np.arange(centre[0] - half[0], centre[0] + half[0] + 1e-9, spacing),
        np.arange(centre[1] - half[1], centre[1] + half[1] + 1e-9, spacing),
        indexing="ij",
    )
    return np.stack([gx.ravel(), gy.ravel()], -1)


def table_points(scene: Scene, centre: np.ndarray, config: PlannerConfig) -> np.ndarray:
    """The table as points: a fine grid (``table_spacing``) of its top within ``table_radius``
    of the object, a coarse one (2.5 x the spacing) over the rest of its top, and a coarse
    layer 6 cm below the top, so that a link cannot pass under the top unseen."""
    table = scene.table
    assert table is not None
    half = 0.5 * table.size
    fine = _grid(centre[:2], np.full(2, config.table_radius), config.table_spacing)
    fine = fine[np.linalg.norm(fine - centre[:2], axis=1) <= config.table_radius]
    coarse = _grid(table.center, half, 2.5 * config.table_spacing)
    top = np.concatenate([fine, coarse[np.linalg.norm(coarse - centre[:2], axis=1) > config.table_radius]])
    top = top[np.all(np.abs(top - table.center) <= half + 1e-9, axis=1)]
    below = _grid(table.center, half, 4 * config.table_spacing)
    return np.concatenate(
        [np.c_[top, np.full(len(top), table.height)], np.c_[below, np.full(len(below), table.height - 0.06)]]
    )


@dataclass
class PlanResult:
    grasp_type: str
    q: np.ndarray  # (m,)
    feasible: bool  # every constraint met by the backend's distances
    objective: float
    contact_distance: np.ndarray  # (C,) by the backend, m
    obstacle_distance: float  # min over links, m
    free_distance: float  # min over free links to the object, m
    closure: ClosureResult
    seconds: float
    calls: int
    restarts: int
    start: str  # the initial pose that led to this result
    iterations: int
    history: list[dict] = field(default_factory=list)  # one entry per restart

    def summary(self) -> dict:
        return {
            "grasp_type": self.grasp_type,
            "feasible": self.feasible,
            "objective": self.objective,
            "contact_distance_max_mm": 1e3 * float(self.contact_distance.max()),
            "contact_distance_min_mm": 1e3 * float(self.contact_distance.min()),
            "obstacle_distance_mm": 1e3 * self.obstacle_distance,
            "free_distance_mm": 1e3 * self.free_distance,
            "force_closure": self.closure.closure,
            "epsilon": self.closure.epsilon,
            "seconds": self.seconds,
            "calls": self.calls,
            "restarts": self.restarts,
            "start": self.start,
            "iterations": self.iterations,
            "history": self.history,
            "q": [float(x) for x in self.q],
        }


class _Evaluation:
    """Objective, constraints and their gradients at q for SLSQP: the values (one
    ``distances`` query over every cloud point) once per q, the gradients (one
    ``point_jacobians`` query at each link's closest object point and closest obstacle
    point) only where SLSQP asks for them."""

    def __init__(
        self,
        backend: Backend,
        problem: PlanningProblem,
        config: PlannerConfig,
        obstacle_mask: np.ndarray | None = None,
    ) -> None:
        self.backend, self.problem, self.config = backend, problem, config
        self.scale = 0.01  # objective and constraints in centimetres, for SLSQP's tolerances
        obstacles = (
            problem.obstacle_points if obstacle_mask is None else problem.obstacle_points[obstacle_mask]
        )
        self.use_obstacles = len(obstacles) > 0
        # the object: its surface and interior points as one cloud (a link sunk into the
        # object is far from the surface but holds interior points), then the obstacles
        self.n_surface = len(problem.object_points)
        self.n_object = self.n_surface + len(problem.object_interior)
        parts = [problem.object_points, problem.object_interior]
        if self.use_obstacles:
            parts.append(obstacles)
        self.points = np.concatenate(parts)  # (N, 3)
        # the table as a half-space: every link origin that starts above its top stays above
        # it (the table's points are a surface: a link that dives through it, between the
        # layers of points, sits under the top unseen; power-0-036 put one 15 cm under)
        self.above_table = problem.links_above_table(backend)
        self._x: np.ndarray | None = None
        self._gx: np.ndarray | None = None
        self.evaluations = 0
        self.gradient_evaluations = 0

    def at(self, x: np.ndarray) -> None:
        """The values at x: f, g, and each link's closest points."""
        if self._x is not None and np.array_equal(x, self._x):
            return
        q = np.clip(x, self.backend.lower, self.backend.upper)
        p, c = self.problem, self.config
        d = self.backend.distances(q, self.points)  # (N, L)
        self.last_distances = d
        self.evaluations += 1
        links = np.arange(d.shape[1])
        self.object_index = np.argmin(d[: self.n_object], axis=0)  # (L,) into surface + interior
        obj = d[self.object_index, links]  # (L,)
        self.surface_index = np.argmin(d[: self.n_surface], axis=0)  # (L,) for the closure check
        dc = obj[p.contact]
        pull, self._w_pull = smooth_max(dc, c.tau)
        push, self._w_push = smooth_max(-dc - c.penetration_allowance, c.tau)
        self.f = (c.lambda1 * pull + c.lambda2 * push) / self.scale
        g = [obj[p.free] - p.free_clearance]
        if self.use_obstacles:
            self.obstacle_index = self.n_object + np.argmin(d[self.n_object :], axis=0)  # (L,)
            obstacle = d[self.obstacle_index, links]
            g.append(obstacle - c.obstacle_clearance)
            self.obstacle_d = float(obstacle.min())
        else:
            self.obstacle_d = math.inf
        if len(self.above_table):
            assert p.table_height is not None
            poses, self._kinematics_jacobian = self.backend.kinematics(q)  # (L, 4, 4), (L, 6, m)
            g.append(poses[self.above_table, 2, 3] - p.table_height)
        self.g = np.concatenate(g) / self.scale
        self.object_d = obj
        self.contact_d = dc
        self.contact_index = self.surface_index[p.contact]
        self.free_d = float(obj[p.free].min()) if len(p.free) else math.inf
        self.q = q
        self._x = np.array(x, copy=True)

    def gradients(self, x: np.ndarray) -> None:
        """dd/dq at x of each link's distance to its closest object and obstacle points."""
        self.at(x)
        if self._gx is not None and np.array_equal(x, self._gx):
            return
        p, c = self.problem, self.config
        n_links = len(self.object_d)
        rows = [self.object_index] + ([self.obstacle_index] if self.use_obstacles else [])
        jac = self.backend.point_jacobians(
            self.q, self.points[np.concatenate(rows)], np.tile(np.arange(n_links), len(rows))
        )  # (K * L, m)
        self.gradient_evaluations += 1
        self.object_jacobian = jac[:n_links]  # (L, m)
        Jc = self.object_jacobian[p.contact]
        self.gf = (c.lambda1 * self._w_pull @ Jc - c.lambda2 * self._w_push @ Jc) / self.scale
        G = [self.object_jacobian[p.free]] + ([jac[n_links:]] if self.use_obstacles else [])
        if len(self.above_table):  # d z / dq of the link origins: the linear rows' z
            G.append(self._kinematics_jacobian[self.above_table, 2, :])
        self.G = np.concatenate(G) / self.scale
        self._gx = np.array(x, copy=True)

    def fun(self, x: np.ndarray) -> float:
        self.at(x)
        return self.f

    def jac(self, x: np.ndarray) -> np.ndarray:
        self.gradients(x)
        return self.gf

    def cons(self, x: np.ndarray) -> np.ndarray:
        self.at(x)
        return self.g

    def cons_jac(self, x: np.ndarray) -> np.ndarray:
        self.gradients(x)
        return self.G

    def start_scores(self, qs: np.ndarray) -> np.ndarray:
        """(B,) how bad each start q (B, m) is, from one batched ``distances_batch`` query:
        the sum of its constraint violations (cm), plus its objective / 1000 (ties)."""
        qs = np.clip(qs, self.backend.lower, self.backend.upper)
        p, c = self.problem, self.config
        d = self.backend.distances_batch(qs, self.points)  # (B, N, L)
        obj = d[:, : self.n_object].min(axis=1)  # (B, L)
        violation = np.maximum(0.0, p.free_clearance - obj[:, p.free]).sum(axis=1)
        if self.use_obstacles:
            obstacle = d[:, self.n_object :].min(axis=1)  # (B, L)
            violation += np.maximum(0.0, c.obstacle_clearance - obstacle).sum(axis=1)
        objective = np.array(
            [
                c.lambda1 * smooth_max(dc, c.tau)[0]
                + c.lambda2 * smooth_max(-dc - c.penetration_allowance, c.tau)[0]
                for dc in obj[:, p.contact]
            ]
        )
        return (violation + 1e-3 * objective) / self.scale

    def obstacles_near(self, radius: float) -> np.ndarray:
        """(M,) bool over the problem's obstacle points: within ``radius`` of some link at
        the last q evaluated (the nearest one at least)."""
        d = self.last_distances[self.n_object :].min(axis=1)  # (M,)
        near = d < radius
        near[np.argmin(d)] = True
        return near

    @property
    def feasible(self) -> bool:
        return bool(np.all(self.g >= -1e-3 / self.scale * 0.1))  # within 0.1 mm


def digits_touching(evaluation: _Evaluation, tolerance: float) -> int:
    """How many of the hand's digits (index, middle, ring, thumb) have a contact link within
    ``tolerance`` of the object (by the backend)."""
    names = list(evaluation.backend.link_names)
    contact = set(evaluation.problem.contact.tolist())
    count = 0
    for links in FINGER_LINKS.values():
        own = [names.index(n) for n in links if names.index(n) in contact]
        if own and float(evaluation.object_d[own].min()) <= tolerance:
            count += 1
    return count


def grasp_closure(evaluation: _Evaluation, problem: PlanningProblem, config: PlannerConfig) -> ClosureResult:
    """Force closure of the contact links within the contact tolerance (by the backend's
    distances), at the object's surface points nearest to them, with their normals."""
    in_contact = evaluation.contact_d <= config.contact_tolerance
    index = evaluation.contact_index[in_contact]
    return force_closure(problem.object_points[index], problem.object_normals[index], config.mu)


def pinch_antipodal(evaluation: _Evaluation, problem: PlanningProblem, config: PlannerConfig) -> bool:
    """Both fingertips within the contact tolerance and antipodal (`antipodal`) at the
    object's surface points nearest to them."""
    if float(evaluation.contact_d.max()) > config.contact_tolerance:
        return False
    index = evaluation.contact_index
    return antipodal(problem.object_points[index], problem.object_normals[index], config.mu)


def grasp_quality(
    evaluation: _Evaluation, problem: PlanningProblem, closure: ClosureResult, config: PlannerConfig
) -> int:
    """2, 1 or 0, best first. Power and wrap: force closure of epsilon ``good_epsilon`` or
    more, force closure, none. Pinch (two point contacts are never in force closure):
    both tips within the tolerance and antipodal, both tips within it, else."""
    if problem.grasp_type == "pinch":
        if pinch_antipodal(evaluation, problem, config):
            return 2
        return int(float(evaluation.contact_d.max()) <= config.contact_tolerance)
    return 2 if closure.epsilon >= config.good_epsilon else int(closure.closure)


def good_enough(evaluation: _Evaluation, touching: int, quality: int) -> bool:
    """A feasible restart that ends the search. Pinch: both tips on the object and antipodal
    (`grasp_quality` 2). Power and wrap: two digits or more on the object
    (`digits_touching`): the lift test's closing brings the others, and a grasp with fewer
    is seldom held (docs/grasp/README.md, fourth pass)."""
    if evaluation.problem.grasp_type == "pinch":
        return quality == 2
    return touching >= 2


def close_hand(evaluation: _Evaluation, q: np.ndarray, config: PlannerConfig) -> np.ndarray:
    """The contact fingers closed onto the object, the arm kept.

    Each finger with a contact link, not yet touching: its three flexion joints (the ones
    the physics check squeezes) turned together by the angle t at which, to first order in
    the backend's dd/dq, its first contact link comes to ``closing_target`` from the
    surface. Every finger's trial, at t and at t / 2, one finger at a time, is checked in
    one batched ``distances_batch`` query against the object and the obstacle points near
    the hand (a finger turned by at most ``closing_max_step`` cannot reach the others): a
    trial is kept where it breaks no constraint of the finger's links (obstacles, the
    table, free links off the object) and sinks no contact link deeper than before (or than
    the allowed penetration). The kept trials together are the next q, evaluated in full;
    ``closing_steps`` such rounds. Returns the closed q (``evaluation`` holds its values).
    """
    p, c = evaluation.problem, config
    names = list(evaluation.backend.link_names)
    contact = set(p.contact.tolist())
    upper = evaluation.backend.upper
    fingers = []
    for finger, links in FINGER_LINKS.items():
        own = [names.index(n) for n in links if names.index(n) in contact]
        if own:
            joints = ARM_JOINTS + FINGER_FIRST_JOINT[finger] + np.array([1, 2, 3])
            fingers.append((np.array(own), np.array([names.index(n) for n in links]), joints))
    is_contact = np.isin(np.arange(len(names)), p.contact)
    q = np.array(q, dtype=np.float64)
    for _ in range(c.closing_steps):
        evaluation.gradients(q)
        if not evaluation.feasible:
            break
        deepest = min(float(evaluation.contact_d.min()), -c.penetration_allowance)
        trials, owners = [], []
        for own, moving, joints in fingers:
            d = evaluation.object_d[own]  # (k,)
            rate = evaluation.object_jacobian[own][:, joints].sum(axis=1)  # (k,) dd/dt, m/rad
            closing = rate < -1e-3
            if float(d.min()) <= c.closing_target + 0.5e-3 or not closing.any():
                continue  # touching, or no closing motion brings it nearer
            t = min(float(np.min((d[closing] - c.closing_target) / -rate[closing])), c.closing_max_step)
            for fraction in (1.0, 0.5):
                trial = q.copy()
                trial[joints] = np.minimum(q[joints] + fraction * t, upper[joints])
                trials.append(trial)
                owners.append(moving)
        if not trials:
            break
        d_now = evaluation.last_distances  # (N, L) at q
        n_obj = evaluation.n_object
        hand = np.unique(np.concatenate([f[1] for f in fingers]))
        near = n_obj + np.flatnonzero(d_now[n_obj:, hand].min(axis=1) < 0.06)  # obstacle points near
        points = np.concatenate([evaluation.points[:n_obj], evaluation.points[near]])
        d = evaluation.backend.distances_batch(np.stack(trials), points)  # (T, N', L)
        obj = d[:, :n_obj].min(axis=1)  # (T, L)
        obstacle = d[:, n_obj:].min(axis=1) if len(near) else np.full_like(obj, np.inf)
        step = q.copy()
        accepted = set()
        for trial, moving, o, ob in zip(trials, owners, obj, obstacle):
            key = int(moving[0])
            if key in accepted:
                continue  # its full step was kept; the half step is not needed
            ok = (
                np.all(ob[moving] >= c.obstacle_clearance - 1e-4)
                and np.all(o[moving][is_contact[moving]] >= deepest - 1e-4)
                and np.all(o[moving][~is_contact[moving]] >= p.free_clearance - 1e-4)
            )
            if ok:
                step[moving_joints(trial, q)] = trial[moving_joints(trial, q)]
                accepted.add(key)
        if not accepted:
            break
        evaluation.at(step)
        if not evaluation.feasible:  # the fingers together break what each alone did not
            evaluation.at(q)
            break
        q = step
    evaluation.at(q)
    return q


def moving_joints(trial: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Indices where ``trial`` differs from ``q``."""
    return np.flatnonzero(trial != q)


def initial_poses(
    backend: Backend, problem: PlanningProblem, config: PlannerConfig, scene: Scene
) -> list[tuple[np.ndarray, str, float]]:
    """IK starts (q, label, residual), best first. Raises OutOfReach."""
    reach = float(np.linalg.norm(problem.centre - SHOULDER))
    if reach > REACH_M:
        raise OutOfReach(
            f"object: its centre {np.round(problem.centre, 3).tolist()} m is {reach:.2f} m from the arm's "
            f"shoulder, beyond its reach of about {REACH_M:.2f} m; move it closer to the base"
        )
    q0 = np.zeros(len(backend.joint_names))
    q0[:ARM_JOINTS] = [0.0, 0.5, 0.0, -1.4, 0.0, 1.0, 0.0]
    q0[ARM_JOINTS:] = preshape(problem.grasp_type)
    q0[:ARM_JOINTS] = np.clip(q0[:ARM_JOINTS], backend.lower[:ARM_JOINTS], backend.upper[:ARM_JOINTS])
    q0[0] = math.atan2(problem.centre[1], problem.centre[0])
    offset = object_offset(problem.grasp_type, problem.radius)
    targets = approach_targets(problem.centre, offset, side_only=problem.grasp_type == "wrap")
    palm = list(backend.link_names).index(PALM)
    qs, residual = solve_palm_ik(backend, targets, q0, palm_index=palm)
    order = np.argsort(residual)
    starts = [(qs[i], targets[i].label, float(residual[i])) for i in order if residual[i] < 0.03]
    if not starts:
        raise OutOfReach(
            f"object ({scene.object.describe()} at {np.round(problem.centre, 3).tolist()} m): no arm pose "
            f"puts the palm at it (closest {1e3 * residual.min():.0f} mm off); it is out of the arm's reach"
        )
    return starts


def plan_grasp(
    backend: Backend, scene: Scene, grasp_type: str, config: PlannerConfig | None = None
) -> PlanResult:
    """Plan one grasp of ``scene.object``. Raises OutOfReach."""
    from scipy.optimize import minimize

    config = config or PlannerConfig()
    started, calls0 = time.perf_counter(), backend.calls
    problem = PlanningProblem.build(scene, grasp_type, backend.link_names, config)
    starts = initial_poses(backend, problem, config, scene)
    if len(starts) > 1 and config.restarts > 1:
        # the starts ranked by how far they break the constraints (an approach with the arm
        # in an obstacle or the fingers in the table first seldom ends feasible): one
        # batched query for all of them
        scores = _Evaluation(backend, problem, config).start_scores(np.stack([s[0] for s in starts]))
        starts = [starts[i] for i in np.argsort(scores, kind="stable")]
    bounds = list(zip(backend.lower, backend.upper))
    best: tuple | None = None
    history = []
    for q_start, label, _residual in starts[: config.restarts]:
        # SLSQP sees the obstacle points within ``active_radius`` of the robot at the start
        # (the far table and obstacles cannot become the closest within one restart's
        # moves); the result is then evaluated, closed and judged against every point
        reduced = None
        if len(problem.obstacle_points):
            start = _Evaluation(backend, problem, config)
            start.at(q_start)
            reduced = start.obstacles_near(config.active_radius)
        search = _Evaluation(backend, problem, config, obstacle_mask=reduced)
        result = minimize(
            search.fun,
            q_start,
            jac=search.jac,
            method="SLSQP",
            bounds=bounds,
            constraints=[{"type": "ineq", "fun": search.cons, "jac": search.cons_jac}],
            options={"maxiter": config.max_iterations, "ftol": config.ftol},
        )
        evaluation = _Evaluation(backend, problem, config)
        q = close_hand(evaluation, np.clip(result.x, backend.lower, backend.upper), config)
        touching = digits_touching(evaluation, config.contact_tolerance)
        closure = grasp_closure(evaluation, problem, config)
        entry = {
            "start": label,
            "objective": evaluation.f * evaluation.scale,
            "feasible": evaluation.feasible,
            "digits_touching": touching,
            "force_closure": closure.closure,
            "epsilon": closure.epsilon,
            "iterations": int(result.nit),
            "evaluations": search.evaluations + evaluation.evaluations,
            "gradient_evaluations": search.gradient_evaluations + evaluation.gradient_evaluations,
            "obstacle_points_searched": int(reduced.sum()) if reduced is not None else 0,
            "message": str(result.message),
        }
        history.append(entry)
        logger.debug("restart %s: %s", label, entry)
        # feasible first, then the grasp's quality by the backend's contacts (force closure;
        # for a pinch antipodal tips), the most digits on the object, the objective
        quality = grasp_quality(evaluation, problem, closure, config)
        entry["quality"] = quality
        key = (not evaluation.feasible, -quality, -touching, evaluation.f)
        if best is None or key < best[0]:
            best = (key, q, evaluation, label, int(result.nit), closure)
        if evaluation.feasible and good_enough(evaluation, touching, quality):
            break  # no further restart
    assert best is not None
    _, q, evaluation, label, nit, closure = best
    return PlanResult(
        grasp_type=grasp_type,
        q=q,
        feasible=evaluation.feasible,
        objective=evaluation.f * evaluation.scale,
        contact_distance=evaluation.contact_d,
        obstacle_distance=evaluation.obstacle_d,
        free_distance=evaluation.free_d,
        closure=closure,
        seconds=time.perf_counter() - started,
        calls=backend.calls - calls0,
        restarts=len(history),
        start=label,
        iterations=nit,
        history=history,
    )
