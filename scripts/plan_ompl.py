#!/usr/bin/env python
"""OMPL RRTConnect for the iiwa among obstacles: the rndf service (a scene, rndf_client.ompl)
against the same planner with PyBullet's collision check, on seeded scenes.

    python scripts/plan_ompl.py [--scenes 10] [--seed 0] [--margin 0.02] [--json out.json]
    python scripts/plan_ompl.py --address localhost:50051     # a running server instead

Each scene is 3-6 boxes and spheres around the robot (seeded), sent to the server as
primitives (their surface points ``--spacing`` apart, about 1,000 points in all); start and
goal are seeded configurations at least ``margin + 2 cm`` from the obstacle points by the
exact mesh distances. Both planners run RRTConnect from the same OMPL seed with the same
time limit, then simplify the path. PyBullet's check: the same URDF in pybullet (its
collision meshes as convex hulls) against the obstacles as solid boxes and spheres, invalid
within ``margin`` (``getClosestPoints``). Every path found is checked against the exact
mesh distances (libigl, ``rndf_training.ground_truth``) to the scene's points at states
at most ``--check-step`` radians apart: its clearance must be at least margin - 3 mm.
Prints a markdown table (medians) and writes every figure with ``--json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rndf.bundled import bundled_model_dir
from rndf.ports import free_port
from rndf.robot import RobotDescription
from rndf_client import DistanceClient
from rndf_client._gen.rndf.v1 import scene_pb2
from rndf_client.scenes import Scene, box, sphere

BIN = Path(sys.executable).parent
TOLERANCE_M = 0.003  # a path's exact clearance may fall short of the margin by this much


# ---------------------------------------------------------------------------------------
# Scenes


@dataclass(frozen=True)
class Obstacle:
    """A box (half extents, yaw) or a sphere (radius in half[0]), metres, base frame."""

    kind: str
    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0

    def primitive(self) -> scene_pb2.Primitive:
        if self.kind == "sphere":
            return sphere(self.center, self.half[0])
        return box(self.center, self.half, (np.cos(self.yaw / 2), 0.0, 0.0, np.sin(self.yaw / 2)))


def make_obstacles(seed: int) -> list[Obstacle]:
    """3-6 boxes and spheres in the ring around the robot's base, seeded: in front of it
    (x > 0, where start and goal are drawn) and within its reach."""
    rng = np.random.default_rng([seed, 37])
    obstacles = []
    for _ in range(int(rng.integers(3, 7))):
        radius, angle, z = rng.uniform(0.4, 0.7), rng.uniform(-1.4, 1.4), rng.uniform(0.2, 0.9)
        center = (float(radius * np.cos(angle)), float(radius * np.sin(angle)), float(z))
        if rng.random() < 0.5:
            half = tuple(float(h) for h in rng.uniform(0.05, 0.12, 3))
            obstacles.append(Obstacle("box", center, half, float(rng.uniform(0, np.pi))))
        else:
            r = float(rng.uniform(0.06, 0.12))
            obstacles.append(Obstacle("sphere", center, (r, r, r)))
    return obstacles


def obstacle_points(obstacles: list[Obstacle], spacing: float) -> np.ndarray:
    """(N, 3) float32: the surface points the server stores for these primitives."""
    from rndf_server.primitives import surface_points

    return np.concatenate([surface_points(o.primitive(), spacing) for o in obstacles])


class ExactClearance:
    """Exact mesh distances (libigl) from the robot's links to a scene's points."""

    def __init__(self, robot: RobotDescription, points: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        from rndf_training.ground_truth import RobotDistanceField

        self.field, self.points, self.tree = RobotDistanceField(robot), points, cKDTree(points)
        self.robot = robot

    def __call__(self, q: np.ndarray, reach: float = 0.5) -> np.ndarray:
        """(C,) the smallest signed distance over links and points at each configuration of
        q (C, m). Only points within ``reach`` of a link origin are measured (every iiwa link
        lies within 0.25 m of its frame; a clearance beyond 0.25 m reads as 0.25 m)."""
        poses = self.robot.forward_kinematics(np.asarray(q, np.float64)).numpy()  # (C, L, 4, 4)
        out = np.full(len(q), 0.25)
        for c in range(len(q)):
            origins = poses[c, :, :3, 3]  # (L, 3)
            near = sorted({i for origin in origins for i in self.tree.query_ball_point(origin, reach)})
            if near:
                d = self.field.signed_distances(q[c:c + 1], self.points[near][None])  # (1, P, L)
                out[c] = min(out[c], float(d.min()))
        return out


def densify(path: np.ndarray, step: float) -> np.ndarray:
    """A path's states (S, m) with states inserted so that no joint moves more than ``step``."""
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(np.abs(b - a).max() / step)))
        out.append(a + (np.arange(1, n + 1)[:, None] / n) * (b - a))
    return np.concatenate(out)


# ---------------------------------------------------------------------------------------
# PyBullet's check


class BulletWorld:
    """The URDF in pybullet (DIRECT) with the obstacles as solid shapes."""

    def __init__(self, robot: RobotDescription, obstacles: list[Obstacle]) -> None:
        import pybullet

        self.p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        self.body = pybullet.loadURDF(str(robot.urdf_path), useFixedBase=True, physicsClientId=self.client)
        names = {pybullet.getJointInfo(self.body, j, physicsClientId=self.client)[1].decode(): j
                 for j in range(pybullet.getNumJoints(self.body, physicsClientId=self.client))}
        self.joints = [names[name] for name in robot.joint_names]
        self.obstacles = []
        for o in obstacles:
            if o.kind == "sphere":
                shape = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=o.half[0],
                                                      physicsClientId=self.client)
                orientation = (0.0, 0.0, 0.0, 1.0)
            else:
                shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=o.half,
                                                      physicsClientId=self.client)
                orientation = (0.0, 0.0, float(np.sin(o.yaw / 2)), float(np.cos(o.yaw / 2)))
            self.obstacles.append(pybullet.createMultiBody(0, shape, basePosition=o.center,
                                                           baseOrientation=orientation,
                                                           physicsClientId=self.client))

    def valid(self, q: list[float], margin: float) -> bool:
        p, client = self.p, self.client
        for joint, value in zip(self.joints, q, strict=True):
            p.resetJointState(self.body, joint, value, physicsClientId=client)
        for obstacle in self.obstacles:
            if p.getClosestPoints(self.body, obstacle, margin, physicsClientId=client):
                return False
        return True

    def close(self) -> None:
        self.p.disconnect(physicsClientId=self.client)


def bullet_checker_class():
    from ompl import base as ob

    class BulletChecker(ob.StateValidityChecker):
        """OMPL's state check by pybullet: invalid within ``margin`` of an obstacle."""

        def __init__(self, si, world: BulletWorld, margin: float) -> None:
            super().__init__(si)
            self.world, self.margin, self.n, self.states = world, margin, si.getStateDimension(), 0

        def isValid(self, state) -> bool:
            self.states += 1
            return bool(self.world.valid([state[j] for j in range(self.n)], self.margin))

    return BulletChecker


# ---------------------------------------------------------------------------------------
# Planning


@dataclass
class Run:
    """One planner on one scene."""

    checker: str
    scene: int
    solved: bool
    plan_s: float
    simplify_s: float
    states_checked: int
    calls: int
    path_states: int
    clearance_m: float  # exact, along the densified simplified path; nan without a path

    @property
    def total_s(self) -> float:
        return self.plan_s + self.simplify_s


def _space(robot: RobotDescription):  # -> (space, si)
    from ompl import base as ob

    space = ob.RealVectorStateSpace(robot.n_joints)
    bounds = ob.RealVectorBounds(robot.n_joints)
    for j, (lo, hi) in enumerate(robot.joint_limits):
        bounds.setLow(j, float(lo))
        bounds.setHigh(j, float(hi))
    space.setBounds(bounds)
    return space, ob.SpaceInformation(space)


def plan(robot: RobotDescription, setup, start: np.ndarray, goal: np.ndarray, time_limit: float):
    """RRTConnect from ``start`` to ``goal`` on a SpaceInformation prepared by ``setup(si)``:
    (solved, plan_s, simplify_s, path (S, m) | None, what setup returned)."""
    from ompl import geometric as og

    space, si = _space(robot)
    keep = setup(si)  # the checkers must outlive planning
    si.setup()
    ss = og.SimpleSetup(si)
    s, g = space.allocState(), space.allocState()
    for j in range(robot.n_joints):
        s[j], g[j] = float(start[j]), float(goal[j])
    ss.setStartAndGoalStates(s, g)
    ss.setPlanner(og.RRTConnect(si))
    t0 = time.perf_counter()
    solved = bool(ss.solve(time_limit)) and ss.haveExactSolutionPath()
    t1 = time.perf_counter()
    if not solved:
        return False, t1 - t0, 0.0, None, keep
    ss.simplifySolution()
    t2 = time.perf_counter()
    path = ss.getSolutionPath()
    states = np.array([[path.getState(i)[j] for j in range(robot.n_joints)]
                       for i in range(path.getStateCount())])
    return True, t1 - t0, t2 - t1, states, keep


def _endpoints(robot, clearance, bullet, margin, rng) -> tuple[np.ndarray, np.ndarray]:
    """A start and a goal 2 cm clear of the margin (exact distances and pybullet) on either
    side of the obstacles (the first joint at -1.2 .. -0.4 and 0.4 .. 1.2 rad), whose straight
    line collides (pybullet), where one is found in 200 tries."""
    def clear(side: float) -> np.ndarray:
        for _ in range(2000):
            q = robot.sample_q(1, rng)[0] * 0.8  # not at the joint limits
            q[0] = side * rng.uniform(0.4, 1.2)
            if bullet.valid(list(q), margin + 0.02) and clearance(q[None])[0] >= margin + 0.02:
                return q
        raise RuntimeError("no clear configuration found in 2000 draws")

    start, goal = clear(-1.0), clear(1.0)
    for _ in range(200):
        line = start + np.linspace(0, 1, 50)[:, None] * (goal - start)
        if not all(bullet.valid(list(q), margin) for q in line):
            break
        start, goal = clear(-1.0), clear(1.0)
    return start, goal


def run_scene(index: int, seed: int, robot: RobotDescription, client: DistanceClient, args) -> list[Run]:
    from rndf_client.ompl import use_scene

    BulletChecker = bullet_checker_class()
    obstacles = make_obstacles(seed + index)
    points = obstacle_points(obstacles, args.spacing)
    clearance = ExactClearance(robot, points)
    bullet = BulletWorld(robot, obstacles)
    rng = np.random.default_rng([seed, index, 1])
    start, goal = _endpoints(robot, clearance, bullet, args.margin, rng)
    runs = []
    try:
        with Scene.register(client, primitives=[o.primitive() for o in obstacles],
                            primitive_spacing=args.spacing) as scene:
            if scene.num_points != len(points):
                raise RuntimeError(f"the server stored {scene.num_points} points, expected {len(points)}")

            def with_service(si):
                return use_scene(si, scene, safety_margin=args.margin)

            def with_bullet(si):
                checker = BulletChecker(si, bullet, args.margin)
                si.setStateValidityChecker(checker)
                return checker

            for name, setup in (("rndf", with_service), ("pybullet", with_bullet)):
                solved, plan_s, simplify_s, path, keep = plan(robot, setup, start, goal, args.time_limit)
                if name == "rndf":
                    checker, motions = keep
                    states, calls = checker.stats.states_checked + motions.stats.states_checked, \
                        checker.stats.calls + motions.stats.calls
                else:
                    states = calls = keep.states
                gap = float("nan") if path is None else float(clearance(densify(path, args.check_step)).min())
                runs.append(Run(name, index, solved, plan_s, simplify_s, states, calls,
                                0 if path is None else len(path), gap))
    finally:
        bullet.close()
    return runs


# ---------------------------------------------------------------------------------------


def _wait_serving(address: str, timeout: float = 120.0) -> None:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    deadline = time.monotonic() + timeout
    with grpc.insecure_channel(address) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.monotonic() < deadline:
            try:
                if stub.Check(health_pb2.HealthCheckRequest(), timeout=1.0).status == \
                        health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.2)
    raise RuntimeError(f"server at {address} did not become SERVING within {timeout} s")


def table(runs: list[Run], margin: float) -> str:
    lines = ["| checker | solved | median plan (s) | median simplify (s) | median plan + simplify (s) | "
             "median states checked | worst exact clearance (mm) | paths >= margin - 3 mm |",
             "|---|---|---|---|---|---|---|---|"]
    for name in ("rndf", "pybullet"):
        mine = [r for r in runs if r.checker == name]
        done = [r for r in mine if r.solved]
        if not done:
            lines.append(f"| {name} | 0 / {len(mine)} | | | | | | |")
            continue
        worst = min(r.clearance_m for r in done)
        ok = sum(r.clearance_m >= margin - TOLERANCE_M for r in done)
        lines.append(
            f"| {name} | {len(done)} / {len(mine)} | {statistics.median(r.plan_s for r in done):.3f} | "
            f"{statistics.median(r.simplify_s for r in done):.3f} | "
            f"{statistics.median(r.total_s for r in done):.3f} | "
            f"{statistics.median(r.states_checked for r in done):.0f} | {worst * 1000:.1f} | "
            f"{ok} / {len(done)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--margin", type=float, default=0.02, help="safety margin, metres")
    parser.add_argument("--spacing", type=float, default=0.025, help="primitives' surface point spacing, m")
    parser.add_argument("--time-limit", type=float, default=20.0, help="seconds per solve")
    parser.add_argument("--check-step", type=float, default=0.01, help="radians between checked states")
    parser.add_argument("--model", default="iiwa-rndf-k64")
    parser.add_argument("--address", help="a running server (default: start one on a free port)")
    parser.add_argument("--torch-threads", type=int, default=1, help="the started server's torch threads")
    parser.add_argument("--json", help="write every run's figures here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_WARN)
    ou.RNG.setSeed(args.seed + 1)  # once, before any sampler exists (OMPL refuses 0)
    robot = RobotDescription.load("iiwa")
    server = None
    address = args.address
    if address is None:
        address = f"127.0.0.1:{free_port()}"
        server = subprocess.Popen([str(BIN / "rndf-server"), "--address", address, "--model-dir",
                                   str(bundled_model_dir()), "--torch-threads", str(args.torch_threads)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs: list[Run] = []
    try:
        _wait_serving(address)
        with DistanceClient(address, model_id=args.model, timeout=30) as client:
            for index in range(args.scenes):
                runs += run_scene(index, args.seed, robot, client, args)
                for r in runs[-2:]:
                    print(f"scene {index} {r.checker}: solved {r.solved}, plan {r.plan_s:.3f} s, simplify "
                          f"{r.simplify_s:.3f} s, {r.states_checked} states, clearance "
                          f"{r.clearance_m * 1000:.1f} mm", flush=True)
    finally:
        if server is not None:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=60)
    print(table(runs, args.margin))
    totals = {name: [r.total_s for r in runs if r.checker == name and r.solved]
              for name in ("rndf", "pybullet")}
    ratio = statistics.median(totals["rndf"]) / statistics.median(totals["pybullet"]) \
        if totals["rndf"] and totals["pybullet"] else float("nan")
    print(f"median plan + simplify, rndf / pybullet: {ratio:.1f}x; cpus {os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "runs": [{**asdict(r), "total_s": r.total_s} for r in runs], "ratio_rndf_over_pybullet": ratio,
            "settings": vars(args), "cpu_count": os.cpu_count(), "load_average": os.getloadavg()}, indent=1))
    rndf_runs = [r for r in runs if r.checker == "rndf"]
    failed = [r for r in rndf_runs if not r.solved or not r.clearance_m >= args.margin - TOLERANCE_M]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
