"""rndf-grasp: whole-body grasp planning for the iiwa + Allegro through the rndf service.

    from rndf_grasp import ServiceBackend, generate_scenes, plan_grasp
    backend = ServiceBackend("localhost:50051")           # the served iiwa-allegro model
    result = plan_grasp(backend, generate_scenes("power", 1, seed=0)[0], "power")

Imports numpy, scipy and the rndf_client SDK only (never torch); the exact backend
(`rndf_grasp.exact`) and the judges (`rndf_grasp.judge`, `rndf_grasp.physics`) are
imported on demand.
"""

from rndf_grasp.backend import MODEL_ID, Backend, ServiceBackend
from rndf_grasp.closure import ClosureResult, force_closure
from rndf_grasp.errors import GraspError, ModelMissing, OutOfReach, SceneError
from rndf_grasp.generator import GRASP_TYPES, generate_scenes
from rndf_grasp.planner import PlannerConfig, PlanResult, plan_grasp
from rndf_grasp.scene import Scene, load_scene, scene_from_dict

__all__ = [
    "GRASP_TYPES",
    "MODEL_ID",
    "Backend",
    "ClosureResult",
    "GraspError",
    "ModelMissing",
    "OutOfReach",
    "PlanResult",
    "PlannerConfig",
    "Scene",
    "SceneError",
    "ServiceBackend",
    "force_closure",
    "generate_scenes",
    "load_scene",
    "plan_grasp",
    "scene_from_dict",
]
