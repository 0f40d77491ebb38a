"""Wall-clock timing of a call, alone or side by side with others (medians and bests)."""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

__all__ = ["load_average", "measure", "measure_side_by_side"]


def _timed(fn: Callable[[], Any], sync: Callable[[], None] | None) -> float:
    """Seconds of one call of ``fn`` (``sync`` after it: a CUDA device's queue)."""
    t0 = time.perf_counter()
    fn()
    if sync:
        sync()
    return time.perf_counter() - t0


def _summary(times: list[float]) -> dict[str, float]:
    return {"median_s": statistics.median(times), "min_s": min(times), "reps": len(times)}


def measure(
    fn: Callable[[], Any],
    *,
    min_time: float,
    min_reps: int = 3,
    max_reps: int = 10_000,
    sync: Callable[[], None] | None = None,
) -> dict[str, float]:
    """Call ``fn`` once to warm up, then until ``min_time`` seconds and ``min_reps`` calls
    have passed; returns the median and the best seconds per call."""
    _timed(fn, sync)
    times: list[float] = []
    started = time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - started < min_time and len(times) < max_reps):
        times.append(_timed(fn, sync))
    return _summary(times)


def measure_side_by_side(
    plans: dict[Any, tuple[Callable[[], Any], float, int]],
    *,
    run_s: float = 0.02,
    max_reps: int = 10_000,
    sync: Callable[[], None] | None = None,
) -> dict[Any, dict[str, float]]:
    """Like ``measure`` for several functions at once, ``plans[key] = (fn, min_time,
    min_reps)``, in rounds: each round calls every function in a run of calls (about
    ``run_s`` seconds, at least 2), until every function has had its time and repetitions;
    so a slow spell of a shared machine hits all of them alike. The first call of each run
    is not counted: it pays for what the previous function left behind (torch's OpenMP
    threads spin-wait for milliseconds after every parallel op, on the cores the next
    function needs; caches). Returns ``measure``'s dict per key."""
    run_length = {}
    for key, (fn, _, _) in plans.items():  # warm-up, and the length of a run
        run_length[key] = 1 + max(1, min(1000, math.ceil(run_s / max(_timed(fn, sync), 1e-7))))
    times: dict[Any, list[float]] = {key: [] for key in plans}

    def done(key: Any) -> bool:
        _, min_time, min_reps = plans[key]
        return len(times[key]) >= max_reps or (len(times[key]) >= min_reps and sum(times[key]) >= min_time)

    while not all(done(key) for key in plans):
        for key, (fn, _, _) in plans.items():
            _timed(fn, sync)  # the run's first call, not counted
            times[key] += [_timed(fn, sync) for _ in range(run_length[key] - 1)]
    return {key: _summary(t) for key, t in times.items()}


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None
