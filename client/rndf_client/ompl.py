"""OMPL validity checking on an rndf scene (extra ``rndf[ompl]``: the ``ompl`` package).

    >>> from ompl import base as ob, geometric as og                           # doctest: +SKIP
    >>> from rndf_client.ompl import use_scene
    >>> space = ob.RealVectorStateSpace(7)          # bounds: the model's joint limits
    >>> si = ob.SpaceInformation(space)
    >>> checker, motions = use_scene(si, scene, safety_margin=0.02)            # rndf_client.scenes.Scene
    >>> si.setup(); planner = og.RRTConnect(si)   # ... solve as usual

``SceneValidityChecker`` answers one state with one CheckCollision on the scene;
``SceneMotionValidator`` checks an edge's states (``validSegmentCount`` of them, the end
state first and the inside in bisection order, as OMPL's DiscreteMotionValidator does) in
one batched call with ``stop_at_first_collision``, so that the server stops at the first
colliding state as OMPL would. Each keeps its last 4,096 answers (by the scene's revision
and the states' exact values: path simplification asks about the same edges again). Both
return plain Python ``bool`` (OMPL's bindings refuse
numpy booleans with ``std::bad_cast``). A failed call (the server unreachable, a deadline,
an expired scene) makes the state or edge invalid and logs a warning, instead of raising
through ``solve()``. States are read as real vectors (joint values in the model's order).
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

try:
    from ompl import base as ob
except ImportError as exc:  # the optional extra
    raise ImportError("rndf_client.ompl needs the ompl package: pip install 'rndf[ompl]'") from exc

from rndf_client._errors import RndfError
from rndf_client.scenes import Scene

__all__ = ["CheckStats", "SceneMotionValidator", "SceneValidityChecker", "bisection_order", "use_scene"]

logger = logging.getLogger(__name__)


@dataclass
class CheckStats:
    """What a checker or validator did: calls to the server, states sent and evaluated,
    failed calls, and seconds spent in calls."""

    calls: int = 0
    states_sent: int = 0
    states_checked: int = 0
    failures: int = 0
    seconds: float = 0.0
    cache_hits: int = 0
    last_error: str = field(default="", repr=False)


def _values(state: Any, n: int) -> list[float]:
    return [state[i] for i in range(n)]


class _Answers:
    """The last ``size`` answers by (scene revision, the states' exact values): OMPL's path
    simplification asks about the same edges again (about one in five here). Failed calls
    are not kept."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._answers: OrderedDict[tuple[Any, ...], bool] = OrderedDict()

    def get(self, key: tuple[Any, ...]) -> bool | None:
        answer = self._answers.get(key)
        if answer is not None:
            self._answers.move_to_end(key)
        return answer

    def put(self, key: tuple[Any, ...], answer: bool) -> None:
        if self.size <= 0:
            return
        self._answers[key] = answer
        if len(self._answers) > self.size:
            self._answers.popitem(last=False)


def _check(scene: Scene, q: np.ndarray, margin: float, stats: CheckStats, timeout: float | None,
           stop_at_first: bool) -> int | None:
    """The first colliding row of q (B, m), -1 for none, None when the call failed."""
    start = time.perf_counter()
    stats.calls += 1
    stats.states_sent += q.shape[0]
    try:
        result = scene.check_collision(q, safety_margin=margin, stop_at_first_collision=stop_at_first,
                                       timeout=timeout)
    except RndfError as exc:
        stats.failures += 1
        stats.last_error = str(exc)
        logger.warning("rndf CheckCollision failed (%s); the state(s) count as invalid", exc)
        return None
    finally:
        stats.seconds += time.perf_counter() - start
    stats.states_checked += result.num_checked
    return int(result.first_collision)


class SceneValidityChecker(ob.StateValidityChecker):  # type: ignore[misc]
    """A state is valid when the robot keeps ``safety_margin`` from the scene."""

    def __init__(self, si: Any, scene: Scene, *, safety_margin: float, timeout: float | None = None,
                 cache_size: int = 4096) -> None:
        super().__init__(si)
        self.scene, self.safety_margin, self.timeout = scene, float(safety_margin), timeout
        self.n_joints = si.getStateDimension()
        self.stats = CheckStats()
        self._answers = _Answers(cache_size)

    def isValid(self, state: Any) -> bool:
        values = _values(state, self.n_joints)
        key = (self.scene.revision, *values)
        known = self._answers.get(key)
        if known is not None:
            self.stats.cache_hits += 1
            return known
        q = np.array([values], dtype=np.float32)  # (1, m)
        first = _check(self.scene, q, self.safety_margin, self.stats, self.timeout, stop_at_first=False)
        if first is None:
            return False
        self._answers.put(key, first == -1)
        return bool(first == -1)


def bisection_order(n: int) -> list[int]:
    """Indices 1 .. n of an edge's states in the order OMPL's DiscreteMotionValidator checks
    them: n (the end) first, then the inside 1 .. n-1 by repeated halving."""
    order, queue = [n], [(1, n - 1)]
    while queue:
        lo, hi = queue.pop(0)
        if lo > hi:
            continue
        mid = (lo + hi) // 2
        order.append(mid)
        queue += [(lo, mid - 1), (mid + 1, hi)]
    return order


class SceneMotionValidator(ob.MotionValidator):  # type: ignore[misc]
    """An edge s1 -> s2 is valid when each of its ``validSegmentCount(s1, s2)`` states after
    s1 is (s1 is valid already, as OMPL assumes); one batched call per edge with early exit."""

    def __init__(self, si: Any, scene: Scene, *, safety_margin: float, timeout: float | None = None,
                 cache_size: int = 4096) -> None:
        super().__init__(si)
        self.si, self.space = si, si.getStateSpace()
        self.scene, self.safety_margin, self.timeout = scene, float(safety_margin), timeout
        self.n_joints = si.getStateDimension()
        self.stats = CheckStats()
        self._answers = _Answers(cache_size)

    def _edge(self, s1: Any, s2: Any) -> tuple[np.ndarray, np.ndarray]:
        """The edge's states in checking order, (n, m) float32, and their indices 1 .. n."""
        n = max(1, int(self.space.validSegmentCount(s1, s2)))
        a = np.array(_values(s1, self.n_joints))
        b = np.array(_values(s2, self.n_joints))
        steps = np.array(bisection_order(n))
        q = a + (steps[:, None] / n) * (b - a)  # (n, m), linear interpolation of real vectors
        return q.astype(np.float32), steps

    def checkMotion(self, s1: Any, s2: Any, last_valid: Any = None) -> bool:
        key = (self.scene.revision, *_values(s1, self.n_joints), *_values(s2, self.n_joints))
        if last_valid is None and self._answers.get(key) is not None:
            self.stats.cache_hits += 1
            return bool(self._answers.get(key))
        q, steps = self._edge(s1, s2)
        stop_early = last_valid is None
        if not stop_early:  # the last valid state is needed: check in order along the edge
            q, steps = q[np.argsort(steps)], np.sort(steps)
        first = _check(self.scene, q, self.safety_margin, self.stats, self.timeout, stop_at_first=True)
        if first is None:
            return False
        self._answers.put(key, first == -1)
        if first == -1:
            return True
        if last_valid is not None:
            self._set_last_valid(s1, s2, last_valid, (steps[first] - 1) / steps.size)
        return False

    def _set_last_valid(self, s1: Any, s2: Any, last_valid: Any, fraction: float) -> None:
        try:
            if last_valid.first is not None:
                self.space.interpolate(s1, s2, fraction, last_valid.first)
            last_valid.second = fraction
        except (AttributeError, TypeError):  # bindings that pass the pair by value
            logger.debug("cannot report the last valid state of a motion", exc_info=True)


def use_scene(si: Any, scene: Scene, *, safety_margin: float, timeout: float | None = None,
              cache_size: int = 4096) -> tuple[SceneValidityChecker, SceneMotionValidator]:
    """Set ``si``'s state validity checker and motion validator to ``scene``'s; returns both
    (keep them referenced for as long as ``si`` plans). ``cache_size``: answers kept per
    checker, keyed by the scene's revision (0: none)."""
    checker = SceneValidityChecker(si, scene, safety_margin=safety_margin, timeout=timeout,
                                   cache_size=cache_size)
    motions = SceneMotionValidator(si, scene, safety_margin=safety_margin, timeout=timeout,
                                   cache_size=cache_size)
    si.setStateValidityChecker(checker)
    si.setMotionValidator(motions)
    return checker, motions
