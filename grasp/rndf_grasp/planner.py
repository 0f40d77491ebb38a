"""The whole-body grasp planner: the RNDF paper's formulation solved with SLSQP.

With d_c the signed distances of the contact links L_c to the object's surface points:

    minimise   lambda1 * max(ReLU(d_c)) + lambda2 * max(ReLU(-d_c - d_p))
    subject to d(link, obstacles) >= d_min   for every link (obstacles and the table)
               d(link, object)    >= 0       for every free link (not in L_c)
               lower <= q <= upper           (joint limits as bounds)

The first term pulls the contact link farthest from the surface onto it, the second pushes
the deepest one out beyond the allowed penetration d_p. SLSQP needs a smooth objective, so
each max(ReLU(x_1..x_n)) = max(0, x_1, .., x_n) is replaced by the log-sum-exp smooth
maximum over {0, x_1, .., x_n} with temperature tau (metres): tau * log(sum exp(x / tau)),
which is within tau * log(n + 1) above the max and whose gradient is the softmax-weighted
mix of the contact links' dd/dq. The constraints take each link's distance to its closest
cloud point and that point's dd/dq from the backend (the service's Jacobians). Each restart
starts from a damped least-squares IK pose that puts the palm at the object; the best
feasible result wins (the lowest objective among those that meet every constraint).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from rndf_grasp.backend import Backend, Closest
from rndf_grasp.closure import ClosureResult, force_closure
from rndf_grasp.errors import OutOfReach
from rndf_grasp.hand import ARM_JOINTS, PALM, contact_links, object_offset, preshape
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
    free_clearance: float = 0.005  # free links from the object, m (the clouds' gaps: > 0)
    tau: float = 0.002  # smooth max temperature, m
    restarts: int = 2
    max_iterations: int = 50
    object_points: int = 300
    interior_points: int = 200
    obstacle_points: int = 100  # per obstacle shape
    table_spacing: float = 0.02  # m
    table_radius: float = 0.3  # table points within this of the object, m
    contact_tolerance: float = 0.005  # a contact link within this of the surface is in contact
    mu: float = 0.5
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
        return cls(grasp_type, points, normals, interior, obstacle_points, contact, free, centre, radius)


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
            "q": [float(x) for x in self.q],
        }


class _Evaluation:
    """Objective, constraints and their gradients at q, computed once per q for SLSQP."""

    def __init__(self, backend: Backend, problem: PlanningProblem, config: PlannerConfig) -> None:
        self.backend, self.problem, self.config = backend, problem, config
        self._x: np.ndarray | None = None
        self.scale = 0.01  # objective and constraints in centimetres, for SLSQP's tolerances
        finite_obstacles = len(problem.obstacle_points) > 0
        self.use_obstacles = finite_obstacles

    def at(self, x: np.ndarray) -> None:
        if self._x is not None and np.array_equal(x, self._x):
            return
        q = np.clip(x, self.backend.lower, self.backend.upper)
        p, c = self.problem, self.config
        clouds = [p.object_points, p.object_interior] + ([p.obstacle_points] if self.use_obstacles else [])
        results = self.backend.closest(q, clouds)
        surface, inner = results[0], results[1]
        # the object: its surface and interior points together (a link inside the object is
        # far from the surface but holds interior points)
        deeper = inner.d < surface.d  # (L,)
        obj = Closest(
            np.where(deeper, inner.d, surface.d),
            surface.index,
            np.where(deeper[:, None], inner.jacobian, surface.jacobian),
        )
        dc, Jc = obj.d[p.contact], obj.jacobian[p.contact]
        pull, w_pull = smooth_max(dc, c.tau)
        push, w_push = smooth_max(-dc - c.penetration_allowance, c.tau)
        self.f = (c.lambda1 * pull + c.lambda2 * push) / self.scale
        self.gf = (c.lambda1 * w_pull @ Jc - c.lambda2 * w_push @ Jc) / self.scale
        g, G = [obj.d[p.free] - c.free_clearance], [obj.jacobian[p.free]]
        if self.use_obstacles:
            g.append(results[2].d - c.obstacle_clearance)
            G.append(results[2].jacobian)
        self.g, self.G = np.concatenate(g) / self.scale, np.concatenate(G) / self.scale
        self.contact_d = dc
        self.contact_index = obj.index[p.contact]
        self.free_d = float(obj.d[p.free].min()) if len(p.free) else math.inf
        self.obstacle_d = float(results[2].d.min()) if self.use_obstacles else math.inf
        self._x = np.array(x, copy=True)

    def fun(self, x: np.ndarray) -> float:
        self.at(x)
        return self.f

    def jac(self, x: np.ndarray) -> np.ndarray:
        self.at(x)
        return self.gf

    def cons(self, x: np.ndarray) -> np.ndarray:
        self.at(x)
        return self.g

    def cons_jac(self, x: np.ndarray) -> np.ndarray:
        self.at(x)
        return self.G

    @property
    def feasible(self) -> bool:
        return bool(np.all(self.g >= -1e-3 / self.scale * 0.1))  # within 0.1 mm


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
    bounds = list(zip(backend.lower, backend.upper))
    best: tuple | None = None
    history = []
    for q_start, label, _residual in starts[: config.restarts]:
        evaluation = _Evaluation(backend, problem, config)
        result = minimize(
            evaluation.fun,
            q_start,
            jac=evaluation.jac,
            method="SLSQP",
            bounds=bounds,
            constraints=[{"type": "ineq", "fun": evaluation.cons, "jac": evaluation.cons_jac}],
            options={"maxiter": config.max_iterations, "ftol": 1e-4},
        )
        q = np.clip(result.x, backend.lower, backend.upper)
        evaluation.at(q)
        entry = {
            "start": label,
            "objective": evaluation.f * evaluation.scale,
            "feasible": evaluation.feasible,
            "iterations": int(result.nit),
            "message": str(result.message),
        }
        history.append(entry)
        logger.debug("restart %s: %s", label, entry)
        key = (not evaluation.feasible, evaluation.f)
        if best is None or key < best[0]:
            best = (key, q, evaluation, label, int(result.nit))
        if evaluation.feasible and float(evaluation.contact_d.max()) <= 2 * config.contact_tolerance:
            break  # every contact link at the surface: good enough, no further restart
    assert best is not None
    _, q, evaluation, label, nit = best
    in_contact = evaluation.contact_d <= config.contact_tolerance
    index = evaluation.contact_index[in_contact]
    closure = force_closure(problem.object_points[index], problem.object_normals[index], config.mu)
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
