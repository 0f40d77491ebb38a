"""SIGTERM (and SIGINT, SIGHUP) at random moments: every stop must drain and exit 0 in time.

    python scripts/sigterm_stress.py --runs 300            # half idle, half under load
    python scripts/sigterm_stress.py --runs 20 --signal SIGHUP

Each run starts ``rndf-server`` on a tiny random model (``rndf_server.testing``), waits
for it to listen, optionally starts client threads that call it in a loop (unary calls
and a stream), waits a random time (0 to 1.5 s), sends the signal, a second one at a
random moment of the drain in a quarter of the runs, and checks that the process exits 0
within the grace period. Prints one line per failure and a summary; exits 1 if any run
failed. Used by tests/integration/test_sigterm_stress.py with a few runs.
"""

from __future__ import annotations

import argparse
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np

from rndf.ports import free_port
from rndf_client._gen.rndf.v1 import rndf_service_pb2 as pb
from rndf_client._gen.rndf.v1 import rndf_service_pb2_grpc as pb_grpc
from rndf_client.wire import encode


@dataclass
class Outcome:
    run: int
    loaded: bool
    exit_code: int | None
    stop_seconds: float
    calls: int
    note: str = ""

    @property
    def ok(self) -> bool:
        return self.exit_code == 0 and not self.note


def server_command() -> list[str]:
    script = Path(sys.executable).with_name("rndf-server")
    return [str(script)] if script.exists() else [sys.executable, "-m", "rndf_server.main"]


def _load(address: str, stop: threading.Event, counter: list[int]) -> None:
    """Unary calls and a stream, in a loop, until ``stop``; errors are expected at the end."""
    rng = np.random.default_rng()
    with grpc.insecure_channel(address) as channel:
        stub = pb_grpc.RndfServiceStub(channel)
        while not stop.is_set():
            q = rng.uniform(-2, 2, (int(rng.integers(1, 64)), 7)).astype(np.float32)
            request = pb.DistanceRequest(
                q=encode(q),
                points=encode(rng.uniform(-1, 1, (q.shape[0], 3)).astype(np.float32)),
                point_mode=pb.POINT_MODE_PAIRED,
                return_jacobian=bool(rng.integers(2)),
            )
            try:
                if rng.random() < 0.2:
                    queries = (
                        pb.StreamDistanceRequest(request_id=str(i), distance=request) for i in range(5)
                    )
                    for _ in stub.StreamDistance(queries, timeout=5):
                        counter[0] += 1
                else:
                    stub.Distance(request, timeout=5)
                    counter[0] += 1
            except grpc.RpcError:
                time.sleep(0.01)


def one_run(
    run: int, model_dir: Path, *, loaded: bool, sig: signal.Signals, grace: float, rng: random.Random
) -> Outcome:
    port = free_port()
    address = f"127.0.0.1:{port}"
    process = subprocess.Popen(
        [
            *server_command(),
            "--model-dir",
            str(model_dir),
            "--address",
            address,
            "--grace-s",
            str(grace),
            "--torch-threads",
            "1",
            "--drain-notice-s",
            str(rng.choice([0.0, 0.2])),
            "--model-poll-s",
            "0.2",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    log: list[str] = []
    listening = threading.Event()

    def read_log() -> None:
        assert process.stderr is not None
        for line in process.stderr:
            log.append(line)
            if "listening on" in line:
                listening.set()

    reader = threading.Thread(target=read_log, daemon=True)
    reader.start()
    stop_load, counter = threading.Event(), [0]
    loaders = []
    try:
        if not listening.wait(60):
            return Outcome(run, loaded, process.poll(), 0.0, 0, "did not start: " + "".join(log[-5:]))
        if loaded:
            loaders = [
                threading.Thread(target=_load, args=(address, stop_load, counter), daemon=True)
                for _ in range(3)
            ]
            for thread in loaders:
                thread.start()
        time.sleep(rng.uniform(0.0, 1.5))
        signalled = time.monotonic()
        process.send_signal(sig)
        if rng.random() < 0.25:  # a second signal during the drain changes nothing
            time.sleep(rng.uniform(0.0, 0.3))
            if process.poll() is None:
                process.send_signal(sig)
        try:
            code = process.wait(timeout=grace + 5)
        except subprocess.TimeoutExpired:
            return Outcome(
                run,
                loaded,
                None,
                time.monotonic() - signalled,
                counter[0],
                "still running after the grace period: " + "".join(log[-3:]),
            )
        seconds = time.monotonic() - signalled
        note = ""
        if seconds > grace:
            note = f"took {seconds:.2f} s, over the grace period: " + "".join(log[-4:])
        if code != 0:
            note = "exit code " + str(code) + ": " + "".join(log[-3:])
        return Outcome(run, loaded, code, seconds, counter[0], note)
    finally:
        stop_load.set()
        for thread in loaders:
            thread.join(10)
        if process.poll() is None:
            process.kill()
            process.wait()
        reader.join(5)
        if process.stderr is not None:
            process.stderr.close()


def stress(
    runs: int,
    *,
    sig: signal.Signals = signal.SIGTERM,
    grace: float = 5.0,
    seed: int = 0,
    model_dir: Path | None = None,
    out=sys.stdout,
) -> list[Outcome]:
    """``runs`` runs, alternately idle and loaded; returns every outcome."""
    from rndf_server.testing import make_checkpoint

    rng = random.Random(seed)
    with tempfile.TemporaryDirectory() as tmp:
        if model_dir is None:
            model_dir = Path(tmp)
            make_checkpoint(model_dir / "arm.safetensors", model_id="arm", weight_gain=1.5)
        outcomes = []
        for run in range(runs):
            outcome = one_run(run, model_dir, loaded=run % 2 == 1, sig=sig, grace=grace, rng=rng)
            outcomes.append(outcome)
            if not outcome.ok:
                load = "loaded" if outcome.loaded else "idle"
                print(f"run {run} ({load}): FAILED: {outcome.note}", file=out)
    return outcomes


def summary(outcomes: list[Outcome], sig: signal.Signals, grace: float) -> str:
    ok = [o for o in outcomes if o.ok]
    seconds = np.array([o.stop_seconds for o in outcomes]) if outcomes else np.zeros(1)
    loaded = [o for o in outcomes if o.loaded]
    return (
        f"{sig.name}: {len(outcomes)} runs ({len(loaded)} under load, {sum(o.calls for o in loaded)} calls "
        f"answered in them), {len(ok)} exited 0 within the {grace:.0f} s grace period; stop time "
        f"median {np.median(seconds):.2f} s, max {seconds.max():.2f} s"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--signal", default="SIGTERM", choices=["SIGTERM", "SIGINT", "SIGHUP"])
    parser.add_argument("--grace-s", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model-dir", type=Path, default=None, help="default: a tiny random model")
    args = parser.parse_args(argv)
    sig = signal.Signals[args.signal]
    outcomes = stress(args.runs, sig=sig, grace=args.grace_s, seed=args.seed, model_dir=args.model_dir)
    print(summary(outcomes, sig, args.grace_s))
    return 0 if all(o.ok for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
