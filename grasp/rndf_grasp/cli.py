"""The ``rndf-grasp`` command line.

    rndf-grasp plan scene.yaml --type power                # plan with the served model
    rndf-grasp plan scene.yaml --type pinch --backend exact --png grasp.png
    rndf-grasp eval --type power --scenes 50 --seed 0      # plan, judge exactly, PyBullet
    rndf-grasp replay results.jsonl --grip-torque 3 --squeeze 0.15   # the lift test again
    rndf-grasp scenes --type wrap --scenes 5 --seed 0 --out scenes/

Errors (a bad scene, an object out of reach, a server without the model) are one line
naming the item, exit status 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from rndf_grasp.backend import MODEL_ID
from rndf_grasp.errors import GraspError
from rndf_grasp.generator import GRASP_TYPES, generate_scenes
from rndf_grasp.planner import PlannerConfig

__all__ = ["main"]

logger = logging.getLogger(__name__)


def _backend(args: argparse.Namespace) -> Any:
    if args.backend == "exact":
        from rndf_grasp.exact import ExactBackend

        return ExactBackend()
    from rndf_grasp.backend import ServiceBackend

    return ServiceBackend(args.address, model_id=args.model_id, timeout=args.timeout)


def _config(args: argparse.Namespace) -> PlannerConfig:
    return PlannerConfig(
        restarts=args.restarts, max_iterations=args.max_iterations, mu=args.mu, seed=args.seed
    )


def _plan(args: argparse.Namespace) -> int:
    from rndf_grasp.planner import plan_grasp
    from rndf_grasp.scene import load_scene

    scene = load_scene(args.scene)
    backend = _backend(args)
    result = plan_grasp(backend, scene, args.type, _config(args))
    report: dict[str, Any] = {"scene": scene.name, "backend": backend.name, "plan": result.summary()}
    if args.judge or args.physics:
        from rndf_grasp.judge import ExactJudge

        judge = ExactJudge(backend if backend.name == "exact" else None, mu=args.mu)
        report["exact"] = judge.judge(scene, args.type, result.q).summary()
        if args.physics:
            from rndf_grasp.evaluation import lift_test

            report["physics"] = lift_test(judge, scene, args.type, result.q, args.mu, _protocol(args))
    if args.png:
        from rndf_grasp.physics import render_png

        render_png(scene, result.q, backend.joint_names, Path(args.png))
    text = json.dumps(report, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


def _protocol(args: argparse.Namespace) -> Any:
    from rndf_grasp.physics import PhysicsProtocol

    for name in ("squeeze", "grip_torque", "settle_s"):
        value = getattr(args, name)
        if value is not None and not (value >= 0 and value < 100):
            raise GraspError(f"--{name.replace('_', '-')}: {value} is not a number in [0, 100)")
    return PhysicsProtocol(squeeze=args.squeeze, grip_torque=args.grip_torque, settle_s=args.settle_s)


def _write_summary(summary: dict, path: str | None) -> None:
    print(json.dumps(summary, indent=2))
    if path:
        Path(path).write_text(json.dumps(summary, indent=2) + "\n")


def _replay(args: argparse.Namespace) -> int:
    from rndf_grasp.evaluation import replay

    try:
        records = [json.loads(line) for line in Path(args.records).read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as exc:
        raise GraspError(f"records {args.records}: not readable as JSON lines ({exc})") from None
    if not records:
        raise GraspError(f"records {args.records}: no records")
    summary = replay(records, protocol=_protocol(args), mu=args.mu, out=Path(args.out) if args.out else None)
    _write_summary(summary, args.summary)
    return 0


def _eval(args: argparse.Namespace) -> int:
    from rndf_grasp.evaluation import evaluate

    backend = _backend(args)
    judge = None
    if backend.name == "exact":
        from rndf_grasp.judge import ExactJudge

        judge = ExactJudge(backend, mu=args.mu)
    out = Path(args.out) if args.out else None
    summary = evaluate(
        backend,
        args.type,
        args.scenes,
        args.seed,
        _config(args),
        physics=not args.no_physics,
        out=out,
        judge=judge,
        render_dir=Path(args.render) if args.render else None,
        n_render=args.n_render,
        protocol=_protocol(args),
    )
    _write_summary(summary, args.summary)
    return 0


def _scenes(args: argparse.Namespace) -> int:
    import yaml

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for scene in generate_scenes(args.type, args.scenes, args.seed):
        (out / f"{scene.name}.yaml").write_text(yaml.safe_dump(scene.to_dict(), sort_keys=False))
        print(out / f"{scene.name}.yaml")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rndf-grasp", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress (INFO)")
    commands = parser.add_subparsers(dest="command", required=True)

    def planning(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("--type", choices=GRASP_TYPES, default="power", help="grasp type (default power)")
        sub.add_argument(
            "--backend",
            choices=("service", "exact"),
            default="service",
            help="distances from the rndf server (default) or from the exact meshes",
        )
        sub.add_argument("--address", default="localhost:50051", help="the rndf server (service backend)")
        sub.add_argument("--model-id", default=MODEL_ID, help=f"the arm-hand model (default {MODEL_ID})")
        sub.add_argument("--timeout", type=float, default=30.0, help="seconds per service call")
        sub.add_argument("--restarts", type=int, default=PlannerConfig.restarts, help="SLSQP restarts")
        sub.add_argument(
            "--max-iterations", type=int, default=PlannerConfig.max_iterations, help="per restart"
        )
        sub.add_argument("--mu", type=float, default=PlannerConfig.mu, help="friction coefficient (0.5)")
        sub.add_argument("--seed", type=int, default=0, help="scene seed (eval) and point sampling seed")

    def lift_test(sub: argparse.ArgumentParser) -> None:
        from rndf_grasp.physics import SQUEEZE_RAD, PhysicsProtocol

        default = PhysicsProtocol()
        sub.add_argument(
            "--squeeze",
            type=float,
            default=None,
            help="rad past the plan the contact fingers close to (default by grasp type: "
            + ", ".join(f"{kind} {rad}" for kind, rad in SQUEEZE_RAD.items())
            + ")",
        )
        sub.add_argument(
            "--grip-torque",
            type=float,
            default=default.grip_torque,
            help=f"the hand motors' torque limit, N m (default {default.grip_torque})",
        )
        sub.add_argument(
            "--settle-s",
            type=float,
            default=default.settle_s,
            help=f"seconds of closing before gravity (default {default.settle_s})",
        )

    plan = commands.add_parser("plan", help="plan one grasp of a scene file")
    plan.add_argument("scene", help="scene file (.yaml, .yml or .json)")
    planning(plan)
    plan.add_argument("--judge", action="store_true", help="also judge the result by exact geometry")
    plan.add_argument("--physics", action="store_true", help="also run the PyBullet lift test")
    plan.add_argument("--png", help="write a picture of the grasp here")
    plan.add_argument("--json", help="write the report here")
    lift_test(plan)
    plan.set_defaults(run=_plan)

    ev = commands.add_parser("eval", help="plan, judge and lift-test randomised scenes")
    planning(ev)
    ev.add_argument("--scenes", type=int, default=50, help="how many scenes (default 50)")
    ev.add_argument("--no-physics", action="store_true", help="skip the PyBullet lift test")
    ev.add_argument("--out", help="JSON lines, one record per scene")
    ev.add_argument("--summary", help="write the summary JSON here")
    ev.add_argument("--render", help="draw the first --n-render grasps into this folder (PNG)")
    ev.add_argument("--n-render", type=int, default=2, help="how many grasps to draw (default 2)")
    lift_test(ev)
    ev.set_defaults(run=_eval)

    rp = commands.add_parser("replay", help="the PyBullet lift test again on the plans of eval's records")
    rp.add_argument("records", help="JSON lines written by rndf-grasp eval --out")
    rp.add_argument("--mu", type=float, default=PlannerConfig.mu, help="friction coefficient (0.5)")
    rp.add_argument("--out", help="the replayed records, JSON lines")
    rp.add_argument("--summary", help="write the summary JSON here")
    lift_test(rp)
    rp.set_defaults(run=_replay)

    sc = commands.add_parser("scenes", help="write randomised scenes as YAML files")
    sc.add_argument("--type", choices=GRASP_TYPES, default="power")
    sc.add_argument("--scenes", type=int, default=5)
    sc.add_argument("--seed", type=int, default=0)
    sc.add_argument("--out", required=True, help="folder for the scene files")
    sc.set_defaults(run=_scenes)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.run(args))
    except GraspError as exc:
        print(f"rndf-grasp: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # the SDK's errors (server unreachable, refused requests)
        from rndf_client import RndfError

        if isinstance(exc, RndfError):
            print(f"rndf-grasp: error: the rndf server at {args.address}: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
