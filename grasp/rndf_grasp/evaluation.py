"""``rndf-grasp eval``: plan every scene of a seed, judge each result by exact geometry and
then in PyBullet, and sum the figures up per grasp type.

Per scene (one JSON record): the planner's own report (feasible by the model, time, calls),
the exact verdict (`judge.Verdict`) and the physics result (`physics.PhysicsResult`). The
summary: held (success), collision avoidance, force closure, mean penetration, every
contact link within 5 mm, planning time per grasp (median, p90), service calls per grasp.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from rndf_grasp.backend import Backend
from rndf_grasp.errors import GraspError
from rndf_grasp.generator import generate_scenes
from rndf_grasp.planner import PlannerConfig, plan_grasp
from rndf_grasp.scene import Scene

__all__ = ["evaluate", "evaluate_scene", "summarise"]

logger = logging.getLogger(__name__)


def evaluate_scene(
    backend: Backend,
    judge: Any,
    scene: Scene,
    grasp_type: str,
    config: PlannerConfig,
    *,
    physics: bool = True,
    render: Path | None = None,
) -> dict[str, Any]:
    """One scene's record: plan, exact verdict, physics (and a picture into ``render``)."""
    from rndf_grasp.hand import PALM
    from rndf_grasp.ik import lift_configuration
    from rndf_grasp.physics import physics_check

    record: dict[str, Any] = {
        "scene": scene.name,
        "object": scene.object.describe(),
        "obstacles": len(scene.obstacles),
    }
    try:
        result = plan_grasp(backend, scene, grasp_type, config)
    except GraspError as exc:  # out of reach: a failed scene, reported as such
        record.update(planned=False, error=str(exc), held=False, collision_free=False, force_closure=False)
        return record
    record.update(planned=True, plan=result.summary())
    verdict = judge.judge(scene, grasp_type, result.q)
    record["exact"] = verdict.summary()
    record["collision_free"] = verdict.collision_free
    record["force_closure"] = verdict.closure.closure
    if physics:
        exact = judge.exact
        q_lift = lift_configuration(exact, result.q, palm_index=list(exact.link_names).index(PALM))
        outcome = physics_check(
            scene, grasp_type, result.q, q_lift, exact.joint_names, exact.upper, mu=config.mu
        )
        record["physics"] = {"held": outcome.held, "lift_m": outcome.lift, "max_gap_m": outcome.max_gap}
        record["held"] = outcome.held
    if render is not None:
        from rndf_grasp.physics import render_png

        render_png(scene, result.q, backend.joint_names, render)
        record["picture"] = str(render)
    return record


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def summarise(records: Iterable[dict[str, Any]], grasp_type: str, backend: str) -> dict[str, Any]:
    records = list(records)
    planned = [r for r in records if r.get("planned")]
    times = [r["plan"]["seconds"] for r in planned]
    calls = [r["plan"]["calls"] for r in planned]
    n = len(records)
    share = lambda key: sum(bool(r.get(key)) for r in records) / n if n else float("nan")  # noqa: E731
    with_physics = [r for r in records if "held" in r]
    return {
        "grasp_type": grasp_type,
        "backend": backend,
        "scenes": n,
        "planned": len(planned),
        "held": sum(bool(r["held"]) for r in with_physics) / len(with_physics) if with_physics else None,
        "collision_free": share("collision_free"),
        "force_closure": share("force_closure"),
        "antipodal": sum(bool(r["exact"].get("antipodal")) for r in planned) / n if n else float("nan"),
        "all_contacts_within_5mm": sum(r["exact"]["all_contacts"] for r in planned) / n
        if n
        else float("nan"),
        "contacts_within_5mm_mean": float(np.mean([r["exact"]["contacts_within_5mm"] for r in planned]))
        if planned
        else None,
        "penetration_mm_mean": float(np.mean([r["exact"]["penetration_mm"] for r in planned]))
        if planned
        else None,
        "feasible_by_backend": sum(r["plan"]["feasible"] for r in planned) / n if n else float("nan"),
        "plan_seconds_median": _percentile(times, 50),
        "plan_seconds_p90": _percentile(times, 90),
        "calls_median": _percentile(calls, 50),
    }


def evaluate(
    backend: Backend,
    grasp_type: str,
    n_scenes: int,
    seed: int,
    config: PlannerConfig,
    *,
    physics: bool = True,
    out: Path | None = None,
    judge: Any = None,
    render_dir: Path | None = None,
    n_render: int = 2,
) -> dict[str, Any]:
    """Evaluate ``n_scenes`` scenes of ``seed``; records go to ``out`` (JSON lines) as they
    finish; the first ``n_render`` grasps are drawn into ``render_dir``. Returns the summary."""
    from rndf_grasp.judge import ExactJudge

    judge = judge or ExactJudge(mu=config.mu)
    scenes = generate_scenes(grasp_type, n_scenes, seed)
    records = []
    handle = out.open("w") if out is not None else None
    try:
        for i, scene in enumerate(scenes):
            started = time.perf_counter()
            picture = None
            if render_dir is not None and i < n_render:
                picture = render_dir / f"{scene.name}-{backend.name}.png"
            record = evaluate_scene(
                backend, judge, scene, grasp_type, config, physics=physics, render=picture
            )
            record["backend"] = backend.name
            records.append(record)
            logger.info(
                "%s %d/%d %s: planned %s held %s collision-free %s closure %s (%.1f s)",
                grasp_type,
                i + 1,
                len(scenes),
                scene.name,
                record.get("planned"),
                record.get("held"),
                record.get("collision_free"),
                record.get("force_closure"),
                time.perf_counter() - started,
            )
            if handle is not None:
                handle.write(json.dumps(record) + "\n")
                handle.flush()
    finally:
        if handle is not None:
            handle.close()
    return summarise(records, grasp_type, backend.name)
