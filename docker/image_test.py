"""Smoke test of the server image (make image-test): start it, wait for SERVING through its
HEALTHCHECK, check one answer against the same model evaluated in-process, stop it with
SIGTERM and check that it exits 0.

    .venv/bin/python docker/image_test.py [--image rndf-server:dev]

The container runs as the image's non-root user with a read-only root file system. The
reference is the bundled checkpoint the server reports (rndf.checkpoint.load_checkpoint)
evaluated on the same compute path (rndf.fast.fast_evaluator; the C kernel here too): it must
agree within 1e-6 m. The eager network's difference is printed beside it (float32 rounding).
Needs Docker, and the repository's virtual environment (torch) for the reference.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time

import numpy as np
import torch

from rndf.bundled import bundled_model_dir
from rndf.checkpoint import load_checkpoint
from rndf.fast import fast_evaluator
from rndf_client import DistanceClient

logger = logging.getLogger(__name__)

TOLERANCE_M = 1e-6
BATCH = 256


def docker(*args: str, check: bool = True) -> str:
    result = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=120)
    if check and result.returncode != 0:
        raise RuntimeError(f"docker {' '.join(args)} failed: {result.stderr.strip()}")
    return result.stdout.strip()


def logs(name: str) -> list[str]:
    """The container's output, stdout and stderr (the server logs to stderr), line by line."""
    result = subprocess.run(["docker", "logs", name], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, timeout=60)
    return result.stdout.splitlines()


def wait_healthy(name: str, timeout_s: float) -> float:
    """Seconds until the container's HEALTHCHECK (grpc.health.v1 SERVING) reports healthy."""
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        state = json.loads(docker("inspect", "-f", "{{json .State}}", name))
        if not state["Running"]:
            output = "\n".join(logs(name))
            raise RuntimeError(f"the container stopped (exit {state['ExitCode']}):\n{output}")
        if state.get("Health", {}).get("Status") == "healthy":
            return time.monotonic() - start
        time.sleep(0.5)
    output = "\n".join(logs(name))
    raise TimeoutError(f"not healthy after {timeout_s:.0f} s:\n{output}")


def inputs(model, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """q (B, m) inside the joint limits, points (B, 3) inside the trained box; float32."""
    limits = model.joint_limits  # (m, 2)
    q = rng.uniform(limits[:, 0], limits[:, 1], size=(BATCH, model.num_joints))
    lower, upper = (np.asarray(corner) for corner in model.trained_box)
    points = rng.uniform(lower, upper, size=(BATCH, 3))
    return q.astype(np.float32), points.astype(np.float32)


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="image-test: %(message)s")
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image", default="rndf-server:dev")
    parser.add_argument("--timeout-s", type=float, default=300.0, help="how long to wait for SERVING")
    args = parser.parse_args()
    name = f"rndf-image-test-{os.getpid()}"
    docker("run", "-d", "--name", name, "--read-only", "--tmpfs", "/tmp", "--cap-drop", "ALL",
           "--security-opt", "no-new-privileges", "-p", "127.0.0.1::50051", args.image)
    try:
        healthy_s = wait_healthy(name, args.timeout_s)
        port = int(docker("port", name, "50051/tcp").splitlines()[0].rsplit(":", 1)[1])
        user = docker("exec", name, "id", "-u")
        logger.info("healthy (grpc.health.v1 SERVING) after %.1f s; port %d; user id %s",
                    healthy_s, port, user)
        loaded = [line for line in logs(name) if "loaded model" in line]
        for line in loaded:
            model_id = line.split("loaded model ", 1)[1].split(" ", 1)[0]
            logger.info("server log: %s ... %s", model_id, line[line.find(" on cpu: "):][:70])
        if not loaded or not all("kernel: native" in line for line in loaded):
            raise AssertionError("the server did not load its models on the native kernel")

        with DistanceClient(f"127.0.0.1:{port}", timeout=30) as client:
            model = client.get_model()
            q, points = inputs(model, np.random.default_rng(0))
            answer = client.distance(q, points, mode="paired").d  # (B, L)
        checkpoint = load_checkpoint(bundled_model_dir() / f"{model.id}.safetensors")
        if checkpoint.model_version != model.version:
            raise AssertionError(f"the image serves {model.id} {model.version}, the checkout has "
                                 f"{checkpoint.model_version}")
        q_t, p_t = torch.from_numpy(q), torch.from_numpy(points)
        reference = fast_evaluator(checkpoint.network).distance(q_t, p_t).numpy()
        with torch.no_grad():
            eager = checkpoint.network(q_t, p_t).numpy()
        error = float(np.abs(answer - reference).max())
        logger.info("%s %s: %d x %d distances; max |image - in-process fast path| = %.3g m (limit %.0e), "
                    "max |image - eager network| = %.3g m", model.id, model.version, *answer.shape, error,
                    TOLERANCE_M, float(np.abs(answer - eager).max()))
        if not error <= TOLERANCE_M:
            raise AssertionError(f"the image's answer differs from the in-process one by {error} m")

        docker("kill", "--signal", "TERM", name)
        code = int(docker("wait", name))
        drained = [line for line in logs(name) if "SIGTERM" in line or "stopped" in line]
        for line in drained:
            logger.info("server log: %s", line[:160])
        logger.info("exit code after SIGTERM: %d", code)
        if code != 0:
            raise AssertionError(f"exit code {code} after SIGTERM")
    finally:
        docker("rm", "-f", name, check=False)
    logger.info("passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
