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
import re
import time
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from rndf_grasp.backend import Backend
from rndf_grasp.errors import GraspError
from rndf_grasp.generator import generate_scenes
from rndf_grasp.physics import DEFAULT_PROTOCOL, PhysicsProtocol, physics_check
from rndf_grasp.planner import PlannerConfig, plan_grasp
from rndf_grasp.scene import Scene

__all__ = ["evaluate", "evaluate_scene", "lift_test", "replay", "summarise"]

logger = logging.getLogger(__name__)


def lift_test(
    judge: Any, scene: Scene, grasp_type: str, q: np.ndarray, mu: float, protocol: PhysicsProtocol
) -> dict[str, Any]:
    """The PyBullet lift test of the hand at ``q`` (the palm lifted 10 cm by the exact IK):
    the record's ``physics`` entry, the protocol included."""
    from rndf_grasp.hand import PALM
    from rndf_grasp.ik import lift_configuration

    exact = judge.exact
    q_lift = lift_configuration(exact, q, palm_index=list(exact.link_names).index(PALM))
    outcome = physics_check(
        scene, grasp_type, q, q_lift, exact.joint_names, exact.upper, mu=mu, protocol=protocol
    )
    used = {**asdict(protocol), "squeeze": protocol.squeeze_for(grasp_type)}
    return {"held": outcome.held, "lift_m": outcome.lift, "max_gap_m": outcome.max_gap, **used}


def evaluate_scene(
    backend: Backend,
    judge: Any,
    scene: Scene,
    grasp_type: str,
    config: PlannerConfig,
    *,
    physics: bool = True,
    render: Path | None = None,
    protocol: PhysicsProtocol = DEFAULT_PROTOCOL,
) -> dict[str, Any]:
    """One scene's record: plan, exact verdict, physics (and a picture into ``render``)."""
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
        record["physics"] = lift_test(judge, scene, grasp_type, result.q, config.mu, protocol)
        record["held"] = record["physics"]["held"]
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
    protocol: PhysicsProtocol = DEFAULT_PROTOCOL,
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
                backend,
                judge,
                scene,
                grasp_type,
                config,
                physics=physics,
                render=picture,
                protocol=protocol,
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


_SCENE_NAME = re.compile(r"^(pinch|power|wrap)-(\d+)-(\d+)$")


def replay(
    records: list[dict[str, Any]],
    *,
    protocol: PhysicsProtocol = DEFAULT_PROTOCOL,
    mu: float = 0.5,
    out: Path | None = None,
) -> dict[str, Any]:
    """The lift test again on recorded plans (``rndf-grasp eval``'s records): each record's
    scene is generated again from its name (``power-0-012``: type, seed, index), its
    planned q lift-tested under ``protocol``; the plan and the exact verdict are kept.
    Writes the new records to ``out`` and returns their summary."""
    from rndf_grasp.judge import ExactJudge

    wanted: dict[tuple[str, int], int] = {}
    for record in records:
        match = _SCENE_NAME.match(str(record.get("scene")))
        if match is None:
            raise GraspError(
                f"record {record.get('scene')!r}: not a generated scene's name (type-seed-index)"
            )
        key = (match[1], int(match[2]))
        wanted[key] = max(wanted.get(key, 0), int(match[3]) + 1)
    scenes = {s.name: s for (kind, seed), n in wanted.items() for s in generate_scenes(kind, n, seed)}
    judge = ExactJudge(mu=mu)
    replayed = []
    for record in records:
        record = dict(record)
        if record.get("planned"):
            q = np.asarray(record["plan"]["q"], dtype=np.float64)
            record["physics"] = lift_test(
                judge, scenes[record["scene"]], record["plan"]["grasp_type"], q, mu, protocol
            )
            record["held"] = record["physics"]["held"]
        replayed.append(record)
    if out is not None:
        out.write_text("".join(json.dumps(r) + "\n" for r in replayed))
    kinds = {str(r["scene"]).split("-")[0] for r in replayed}
    backend = str(replayed[0].get("backend", "?")) if replayed else "?"
    return summarise(replayed, "/".join(sorted(kinds)), backend)
