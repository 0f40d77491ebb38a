"""The compose stack under load with a replica killed (docker/compose.yaml; make compose-test).

    python docker/compose_test.py [--requests 10000] [--threads 4] [--kill-at 0.3] [--keep]

1. Brings the stack up (two rndf-server replicas, HAProxy, Prometheus) and waits until the
   proxy answers.
2. Latency, one request at a time: --latency-requests Distance calls straight to replica b,
   then as many through the proxy (p50 / p99 of each; 50 warm-up calls before each).
3. --requests Distance calls through the proxy from --threads threads sharing one
   rndf_client.DistanceClient (one HTTP/2 connection to the proxy: the proxy balances its
   streams), with the SDK's retry policy (UNAVAILABLE retried by gRPC); once --kill-at of them
   are answered, replica a is killed (docker kill, SIGKILL). Each replica's
   rndf_requests_total{method="Distance",code="OK"} is read from its /metrics every 0.1 s
   (the killed one's last reading stands), and Prometheus is asked what it scraped.
4. Prints the figures and takes the stack down (unless --keep).

Needs Docker with the images of make compose-images, and the client SDK (rndf_client).
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np

from rndf_client import DistanceClient, RetryPolicy, RndfError

logger = logging.getLogger(__name__)

COMPOSE_FILE = Path(__file__).with_name("compose.yaml")
PROJECT = "rndf-compose-test"
PROXY, REPLICA_A, REPLICA_B = "127.0.0.1:50061", "127.0.0.1:50062", "127.0.0.1:50063"
METRICS = {"rndf-a": "http://127.0.0.1:19464/metrics", "rndf-b": "http://127.0.0.1:19465/metrics"}
PROMETHEUS = "http://127.0.0.1:19090"
BATCH = 16  # (q, point) pairs per request
RETRY = RetryPolicy(max_attempts=5, initial_backoff_s=0.05, max_backoff_s=0.5)
_OK_DISTANCE = re.compile(
    r'^rndf_requests_total\{(?=[^}]*method="Distance")(?=[^}]*code="OK")[^}]*\}\s+(\S+)', re.MULTILINE)


def compose_command() -> list[str]:
    """``docker compose`` where the plugin is installed, else ``docker-compose``."""
    plugin = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
    if plugin.returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise RuntimeError("neither docker compose nor docker-compose is installed")


def compose(*args: str) -> None:
    command = [*compose_command(), "-p", PROJECT, "-f", str(COMPOSE_FILE), *args]
    subprocess.run(command, check=True, timeout=600)


def container(service: str) -> str:
    result = subprocess.run([*compose_command(), "-p", PROJECT, "-f", str(COMPOSE_FILE), "ps", "-q", service],
                            capture_output=True, text=True, check=True, timeout=60)
    return result.stdout.strip()


def ok_distance_calls(url: str) -> float | None:
    """rndf_requests_total{method="Distance",code="OK"} at ``url``; None if it does not answer."""
    try:
        with urllib.request.urlopen(url, timeout=1) as reply:
            text = reply.read().decode()
    except OSError:
        return None
    match = _OK_DISTANCE.search(text)
    return float(match.group(1)) if match else 0.0


def prometheus_query(expression: str) -> list[dict]:
    url = f"{PROMETHEUS}/api/v1/query?" + urllib.parse.urlencode({"query": expression})
    with urllib.request.urlopen(url, timeout=5) as reply:
        return json.loads(reply.read())["data"]["result"]


class MetricsPoller(threading.Thread):
    """Reads every replica's counter every 0.1 s and keeps the last answer of each."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.last: dict[str, float] = {}
        self.stopping = threading.Event()

    def poll(self) -> None:
        for name, url in METRICS.items():
            value = ok_distance_calls(url)
            if value is not None:
                self.last[name] = value

    def run(self) -> None:
        while not self.stopping.wait(0.1):
            self.poll()


def make_inputs(client: DistanceClient, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """q (BATCH, m) inside the joint limits, points (BATCH, 3) inside the trained box."""
    model = client.get_model()
    limits = model.joint_limits  # (m, 2)
    lower, upper = (np.asarray(corner) for corner in model.trained_box)
    q = rng.uniform(limits[:, 0], limits[:, 1], size=(BATCH, model.num_joints)).astype(np.float32)
    return q, rng.uniform(lower, upper, size=(BATCH, 3)).astype(np.float32)


def wait_for(address: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    with DistanceClient(address, timeout=5, retry=RETRY) as client:
        while True:
            try:
                client.get_model()
                return
            except RndfError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(1)


def sequential_latency(address: str, n: int, q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Seconds per Distance call, one call at a time (after 50 warm-up calls)."""
    with DistanceClient(address, timeout=10, retry=RETRY) as client:
        for _ in range(50):
            client.distance(q, points, mode="paired")
        seconds = np.empty(n)
        for i in range(n):
            start = time.perf_counter()
            client.distance(q, points, mode="paired")
            seconds[i] = time.perf_counter() - start
    return seconds


def ms(seconds: np.ndarray, pct: float) -> float:
    return float(np.percentile(seconds, pct) * 1e3)


def failover_run(n: int, threads: int, kill_at: float, q: np.ndarray, points: np.ndarray) -> dict:
    """``n`` calls through the proxy from ``threads`` threads; replica a killed at ``kill_at``."""
    poller = MetricsPoller()
    poller.poll()
    before = dict(poller.last)
    poller.start()
    counter = iter(range(n))
    lock = threading.Lock()
    done, failures, seconds = [0], [], np.zeros(n)
    killed = threading.Event()
    kill_time = [0.0]

    def worker(client: DistanceClient) -> None:
        while True:
            with lock:
                i = next(counter, None)
            if i is None:
                return
            start = time.perf_counter()
            try:
                client.distance(q, points, mode="paired")
            except RndfError as e:
                failures.append(f"{type(e).__name__}: {e}")
            seconds[i] = time.perf_counter() - start
            with lock:
                done[0] += 1
                kill_now = done[0] >= kill_at * n and not killed.is_set()
                if kill_now:
                    killed.set()
            if kill_now:
                kill_time[0] = time.perf_counter()
                subprocess.run(["docker", "kill", container("rndf-a")], check=True, capture_output=True)
                logger.info("killed rndf-a after %d answered calls", done[0])

    with DistanceClient(PROXY, timeout=10, retry=RETRY) as client:
        start = time.perf_counter()
        pool = [threading.Thread(target=worker, args=(client,)) for _ in range(threads)]
        for thread in pool:
            thread.start()
        for thread in pool:
            thread.join()
        wall = time.perf_counter() - start
    time.sleep(0.3)
    poller.stopping.set()
    poller.join()
    poller.poll()
    per_replica = {name: poller.last.get(name, 0.0) - before.get(name, 0.0) for name in METRICS}
    return {"wall_s": wall, "failures": failures, "seconds": seconds, "per_replica": per_replica,
            "kill_after_s": kill_time[0] - start}


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="compose-test: %(message)s")
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=10_000)
    parser.add_argument("--threads", type=int, default=4)
    parser.add_argument("--kill-at", type=float, default=0.3, help="fraction answered before the kill")
    parser.add_argument("--latency-requests", type=int, default=2000)
    parser.add_argument("--keep", action="store_true", help="leave the stack up")
    args = parser.parse_args()

    compose("up", "-d")
    try:
        wait_for(PROXY, 300)
        with DistanceClient(PROXY, timeout=10, retry=RETRY) as client:
            q, points = make_inputs(client, np.random.default_rng(0))
        direct = sequential_latency(REPLICA_B, args.latency_requests, q, points)
        proxied = sequential_latency(PROXY, args.latency_requests, q, points)
        run = failover_run(args.requests, args.threads, args.kill_at, q, points)
        time.sleep(4)  # two scrapes after the end
        scraped = {r["metric"].get("instance", "?"): float(r["value"][1]) for r in prometheus_query(
            'sum by (instance) (last_over_time(rndf_requests_total{method="Distance",code="OK"}[10m]))')}
        up = {r["metric"].get("instance", "?"): r["value"][1] for r in prometheus_query('up{job="rndf"}')}
    finally:
        if not args.keep:
            compose("down", "--volumes", "--remove-orphans")

    counts = run["per_replica"]
    print(f"\nlatency, one call at a time, {args.latency_requests} calls of {BATCH} (q, point) pairs:")
    print(f"  direct to rndf-b   p50 {ms(direct, 50):7.3f} ms   p99 {ms(direct, 99):7.3f} ms")
    print(f"  through the proxy  p50 {ms(proxied, 50):7.3f} ms   p99 {ms(proxied, 99):7.3f} ms")
    print(f"\n{args.requests} calls through the proxy, {args.threads} threads on one client "
          f"(RetryPolicy max_attempts={RETRY.max_attempts}), "
          f"rndf-a killed after {run['kill_after_s']:.1f} s:")
    print(f"  wall {run['wall_s']:.1f} s ({args.requests / run['wall_s']:.0f} calls/s), "
          f"p50 {ms(run['seconds'], 50):.3f} ms, p99 {ms(run['seconds'], 99):.3f} ms, "
          f"max {run['seconds'].max() * 1e3:.1f} ms")
    print(f"  failed calls: {len(run['failures'])}")
    for failure in sorted(set(run["failures"]))[:5]:
        print(f"    {failure}")
    for name, count in counts.items():
        print(f"  {name}: {count:.0f} Distance calls answered OK (its rndf_requests_total)")
    print(f"  sum over replicas: {sum(counts.values()):.0f} (rndf-a's last reading is up to 0.1 s older "
          "than its death: what it answered after that is missing here)")
    print(f"  Prometheus, last scraped rndf_requests_total{{method=\"Distance\",code=\"OK\"}} by instance "
          f"(the latency calls included): {scraped}; up now: {up}")
    return 0 if not run["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
