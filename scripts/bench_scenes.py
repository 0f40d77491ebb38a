#!/usr/bin/env python
"""CheckCollision on planning scenes against the bare grpcio floor, side by side in one run.

    python scripts/bench_scenes.py [--calls 300] [--rounds 5] [--json out.json]
    python scripts/bench_scenes.py --baseline-env RNDF_NATIVE_CULL=0   # the numpy culling beside

Starts ``rndf-server`` (the bundled models, ``--torch-threads``, ``--model-poll-s 0`` so that
a checkpoint rewritten during the run does not reload models mid-measurement, and
``--server-args``) and a bare grpc server
whose CheckCollision handler only returns a prepared response of the same size as the real
one (a subprocess each, as in scripts/grpc_floor.py), and times blocking calls from this
process, the modes interleaved round by round so that the machine's load falls on all alike:

- floor: 1 configuration, the request and response sizes of a scene call, a prepared
  request sent by the bare generated stub (transport alone);
- floor (client): the same server called as the scene modes are, through
  ``rndf_client.scenes.Scene.check_collision`` (building the request, decoding the
  answer), so that the ratio to it leaves the client's own work out of the server's cost;
- scene 1k: 1 configuration against a ~1,000-point planning scene (plan_ompl.py's seeded
  obstacles as surface points) registered once, culled;
- scene 10k: the same scene plus 9,000 points 1.5 m and more from the robot's base;
- points 1k: the 1,000 points sent with every call (no scene, no culling), for reference;
- points 1: one far point sent with the call: the server's fixed cost of a CheckCollision;
- edge 1k / edge 10k: 32 configurations per call (an edge), per configuration.

Configurations are seeded and uniform in the joint limits (some collide). Prints a markdown
table of p50s and the target ratios, and the machine's load average.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from plan_ompl import _wait_serving, make_obstacles, obstacle_points

from rndf.bundled import bundled_model_dir
from rndf.ports import free_port
from rndf_client import DistanceClient
from rndf_client._gen.rndf.v1 import rndf_service_pb2, rndf_service_pb2_grpc, scene_pb2
from rndf_client.scenes import Scene
from rndf_client.wire import encode

BIN = Path(sys.executable).parent
MARGIN = 0.02
EDGE = 32


def floor_response() -> rndf_service_pb2.CheckCollisionResponse:
    """A 1-configuration CheckCollisionResponse as the server sends it."""
    return rndf_service_pb2.CheckCollisionResponse(
        model_id="iiwa-rndf-k64", model_version="2.0.0", collided=encode(np.zeros(1, bool)),
        min_distance=encode(np.zeros(1, np.float32)), closest_link=encode(np.zeros(1, np.int32)),
        closest_point=encode(np.zeros(1, np.int32)), first_collision=-1, num_checked=1)


def serve_floor(port: int) -> None:
    from concurrent.futures import ThreadPoolExecutor

    response = floor_response()

    class Floor(rndf_service_pb2_grpc.RndfServiceServicer):
        def CheckCollision(self, request, context):
            return response

        def RegisterScene(self, request, context):  # for the client's Scene object; nothing stored
            return scene_pb2.RegisterSceneResponse(scene=scene_pb2.SceneInfo(
                scene_id="floor", model_id="iiwa-rndf-k64", num_points=request.points.shape[0]))

    server = grpc.server(ThreadPoolExecutor(max_workers=8))
    rndf_service_pb2_grpc.add_RndfServiceServicer_to_server(Floor(), server)
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    server.wait_for_termination()


def far_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points 1.5 to 2.5 m from the base axis, away from the robot."""
    radius, angle = rng.uniform(1.5, 2.5, n), rng.uniform(0, 2 * np.pi, n)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(0.0, 1.5, n)],
                    axis=1).astype(np.float32)


def main(argv: list[str] | None = None) -> int:
    if argv is None and len(sys.argv) == 3 and sys.argv[1] == "--serve-floor":
        serve_floor(int(sys.argv[2]))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=300, help="calls per mode and round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--scene-seed", type=int, default=3)
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--model", default="iiwa-rndf-k64")
    parser.add_argument("--server-args", default="", help="extra rndf-server flags (one string)")
    parser.add_argument("--baseline-env", metavar="VAR=VALUE", action="append", default=[],
                        help="also time the scene modes on a second rndf-server started with these "
                             "environment variables (e.g. RNDF_NATIVE_CULL=0), interleaved")
    parser.add_argument("--json")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(0)
    near = obstacle_points(make_obstacles(args.scene_seed), 0.025)
    near = near[rng.permutation(len(near))[:1000]] if len(near) > 1000 else near
    far = far_points(10_000 - len(near), rng)
    address, floor_address = f"127.0.0.1:{free_port()}", f"127.0.0.1:{free_port()}"
    server = subprocess.Popen([str(BIN / "rndf-server"), "--address", address, "--model-dir",
                               str(bundled_model_dir()), "--torch-threads", str(args.torch_threads),
                               "--model-poll-s", "0", *args.server_args.split()],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    floor = subprocess.Popen([sys.executable, __file__, "--serve-floor", floor_address.split(":")[1]])
    baseline = baseline_address = None
    if args.baseline_env:
        baseline_address = f"127.0.0.1:{free_port()}"
        env = dict(os.environ, **dict(item.split("=", 1) for item in args.baseline_env))
        baseline = subprocess.Popen([str(BIN / "rndf-server"), "--address", baseline_address, "--model-dir",
                                     str(bundled_model_dir()), "--torch-threads", str(args.torch_threads),
                                     "--model-poll-s", "0", *args.server_args.split()],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    times: dict[str, list[float]] = {}
    try:
        _wait_serving(address)
        if baseline_address is not None:
            _wait_serving(baseline_address)
        with DistanceClient(address, model_id=args.model, timeout=30) as client, \
                DistanceClient(floor_address, model_id=args.model, timeout=30) as floor_client, \
                grpc.insecure_channel(floor_address) as channel:
            grpc.channel_ready_future(channel).result(timeout=30)
            floor_stub = rndf_service_pb2_grpc.RndfServiceStub(channel)
            scene_1k = Scene.register(client, near)
            floor_scene = Scene.register(floor_client, near)
            scene_10k = Scene.register(client, np.concatenate([near, far]))
            model = client.get_model()
            lower = np.array([j.lower for j in model.joints])
            upper = np.array([j.upper for j in model.joints])
            q = rng.uniform(lower, upper, (4096, len(lower))).astype(np.float32)
            one = scene_1k.collision_request(q[0], safety_margin=MARGIN)
            floor_request = rndf_service_pb2.CheckCollisionRequest()
            floor_request.CopyFrom(one)
            modes = {
                "floor": lambda i: floor_stub.CheckCollision(floor_request),
                "floor (client)": lambda i: floor_scene.check_collision(q[i], safety_margin=MARGIN),
                "scene 1k": lambda i: scene_1k.check_collision(q[i], safety_margin=MARGIN),
                "scene 10k": lambda i: scene_10k.check_collision(q[i], safety_margin=MARGIN),
                "points 1k": lambda i: client.check_collision(q[i], near, safety_margin=MARGIN),
                "points 1": lambda i: client.check_collision(q[i], far[:1], safety_margin=MARGIN),
                "edge 1k": lambda i: scene_1k.check_collision(q[i:i + EDGE], safety_margin=MARGIN),
                "edge 10k": lambda i: scene_10k.check_collision(q[i:i + EDGE], safety_margin=MARGIN),
            }
            if baseline_address is not None:
                base_client = DistanceClient(baseline_address, model_id=args.model, timeout=30)
                base_1k, base_10k = Scene.register(base_client, near), Scene.register(
                    base_client, np.concatenate([near, far]))
                tag = " [" + " ".join(args.baseline_env) + "]"
                modes.update({
                    "scene 1k" + tag: lambda i: base_1k.check_collision(q[i], safety_margin=MARGIN),
                    "scene 10k" + tag: lambda i: base_10k.check_collision(q[i], safety_margin=MARGIN),
                    "edge 1k" + tag: lambda i: base_1k.check_collision(q[i:i + EDGE], safety_margin=MARGIN),
                    "edge 10k" + tag: lambda i: base_10k.check_collision(q[i:i + EDGE], safety_margin=MARGIN),
                })
            for call in modes.values():  # warm-up
                for i in range(30):
                    call(i)
            for _ in range(args.rounds):
                for name, call in modes.items():
                    for i in range(args.calls):
                        start = time.perf_counter()
                        call((i * 7) % 4000)
                        times.setdefault(name, []).append(time.perf_counter() - start)
            scene_1k.delete()
            scene_10k.delete()
            if baseline_address is not None:
                base_client.close()
    finally:
        server.send_signal(signal.SIGTERM)
        floor.terminate()
        if baseline is not None:
            baseline.send_signal(signal.SIGTERM)
            baseline.wait(timeout=60)
        server.wait(timeout=60)
        floor.wait(timeout=60)
    p50 = {name: statistics.median(t) * 1e3 for name, t in times.items()}
    per_config = {name: p50[name] / (EDGE if name.startswith("edge") else 1) for name in p50}
    for name in [n for n in p50 if "[" in n]:  # the baseline server's against this one's
        print(f"{name} / {name.split(' [')[0]}: {p50[name] / p50[name.split(' [')[0]]:.2f}")
    ratios = {
        "scene 1k / floor (target <= 1.5)": p50["scene 1k"] / p50["floor"],
        "scene 1k / floor through the client (target <= 1.5)": p50["scene 1k"] / p50["floor (client)"],
        "scene 10k / scene 1k, 1 configuration (target <= 2)": p50["scene 10k"] / p50["scene 1k"],
        "edge 10k / edge 1k, per configuration (target <= 2)": p50["edge 10k"] / p50["edge 1k"],
        "points 1k / scene 1k": p50["points 1k"] / p50["scene 1k"],
        "points 1 / floor (the server's fixed cost)": p50["points 1"] / p50["floor"],
    }
    print("| call | p50 (ms) | per configuration (ms) |\n|---|---|---|")
    for name in times:
        print(f"| {name} | {p50[name]:.3f} | {per_config[name]:.3f} |")
    for name, value in ratios.items():
        print(f"{name}: {value:.2f}")
    load = os.getloadavg()
    print(f"cpus {os.cpu_count()}, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}; "
          f"scene points {len(near)} + {len(far)}")
    if args.json:
        Path(args.json).write_text(json.dumps({"p50_ms": p50, "per_config_ms": per_config, "ratios": ratios,
                                               "cpu_count": os.cpu_count(), "load_average": load,
                                               "settings": vars(args)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
