"""The models a running server hosts: load, check, warm up, batch; rescan and swap.

A ``ModelHost`` owns one model directory. Each ``*.safetensors`` file in it is loaded
(``rndf.checkpoint`` checks its format and integrity digests), and so is each composite
description ``*.composite.json`` (``rndf.composite``: several checkpoints joined through an
arm's kinematics, served as one model; checkpoints it names in subfolders are not served on
their own; a change to any file it names reloads it), wrapped in an evaluator and
probed: a few configurations across the trained joint domain at points across the trained
box, values and derivatives, must all be finite, or the file is refused. A model that
passes gets its own batcher and is served.

The set of served models (``service.ServingSet``) is immutable and replaced as a whole:

- at start, and then every ``poll_s`` seconds, the directory is rescanned; a new or
  changed file is loaded and checked while the old version keeps serving, then the new
  set is swapped in; a file that fails keeps its old version serving (and is retried
  when it changes again);
- a removed file's model leaves the set, and its batcher is stopped once the calls that
  took the old set have had ``retire_after_s`` to submit: its queued requests are answered;
- two files claiming one model id: the one named ``<id>.safetensors`` (or
  ``<id>.composite.json``) is served and the
  other refused; if neither is, both are refused (either could be the wrong model). The
  other models are served either way, and the log says which files were refused and why.

Knows nothing of gRPC: the server is told of every swap through ``on_swap``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from rndf.bounded import BoundedNetwork, far_field_of
from rndf.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from rndf.composite import COMPOSITE_SUFFIX, load_composite
from rndf.domain import Domain
from rndf_server import compute, culling
from rndf_server.batcher import Batcher
from rndf_server.config import ServerConfig
from rndf_server.errors import ServiceError, StartupError
from rndf_server.metrics import Metrics
from rndf_server.registry import ModelRegistry, ServedModel
from rndf_server.service import ServingSet

__all__ = ["ModelHost", "probe"]

logger = logging.getLogger(__name__)

# (st_mtime_ns, st_size) of a checkpoint file; of a composite description, those of the
# description and of every file it names
_Stamp = tuple[int, ...]


@dataclass(frozen=True, eq=False)
class _Hosted:
    """One loaded file: its model, evaluator and running batcher."""

    path: Path
    stamp: _Stamp
    model: ServedModel
    evaluator: compute.Evaluator
    batcher: Batcher


_UNBOXED_BOUND_M = 100.0  # |d| bound at the probe points of a model without a trained box


def probe(model: ServedModel, evaluator: compute.Evaluator, n_configs: int = 6) -> None:
    """Evaluate ``model`` at a few configurations across its trained joint domain (its
    corners, zero, seeded random ones) and points across its trained box (or the unit cube
    around the base), values and every derivative; raise ServiceError if any output is not
    finite, or if a distance is impossible: every link lies inside the trained box, so no
    point of the box is farther than the box's diagonal from a link (or deeper inside one).
    It also warms the model up, so that the first request pays no lazy setup."""
    rng = np.random.default_rng(0)
    lower = np.where(np.isfinite(model.trained_lower), model.trained_lower, -np.pi)
    upper = np.where(np.isfinite(model.trained_upper), model.trained_upper, np.pi)
    q = np.concatenate(
        [np.zeros((1, model.n_joints)), lower[None], upper[None],
         rng.uniform(lower, upper, size=(n_configs, model.n_joints))]
    )  # (C, m)
    box = model.checkpoint.domain or Domain((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    corners = np.array(np.meshgrid(*zip(box.lower, box.upper, strict=True))).reshape(3, -1).T  # (8, 3)
    points = np.concatenate([corners, rng.uniform(box.lower, box.upper, size=(8, 3))])  # (P, 3)
    q_rows = np.repeat(q, len(points), axis=0)  # (C * P, m): every point at every configuration
    p_rows = np.tile(points, (len(q), 1))  # (C * P, 3)
    qt = torch.as_tensor(q_rows, dtype=torch.float32, device=model.device)
    pt = torch.as_tensor(p_rows, dtype=torch.float32, device=model.device)
    diagonal = float(np.linalg.norm(np.subtract(box.upper, box.lower)))
    bound = diagonal if model.checkpoint.domain is not None else _UNBOXED_BOUND_M
    for kind in (compute.Kind(False, False), compute.Kind(True, True), compute.Kind(True, True, True)):
        outputs = evaluator(kind, qt, pt)  # raises NonFiniteOutput on any NaN or inf
        worst = float(outputs.d.abs().max())
        if worst > bound:
            raise ServiceError(
                f"the model gives |d| = {worst:.3g} m at a probe point of its trained box, more than "
                f"the box's diagonal ({bound:.3g} m): its weights are implausible (diverged or altered)"
            )


class ModelHost:
    """Loads, checks and serves the checkpoints of ``config``'s model directory.

    Args:
        config: the server's settings (directory, device, batching, chunks, default model).
        device: where models run.
        metrics: model info and per-model series.
        on_swap: called with each new ServingSet (at start, then after each change).
        retire_after_s: how long a replaced batcher keeps taking work before it drains.
    """

    def __init__(
        self,
        config: ServerConfig,
        device: torch.device,
        metrics: Metrics,
        on_swap: Callable[[ServingSet], None],
        *,
        retire_after_s: float = 1.0,
    ) -> None:
        self._config = config
        self._directory = config.resolved_model_dir
        self._default_id = config.resolved_default_model
        self._device = device
        self._metrics = metrics
        self._on_swap = on_swap
        self._retire_after_s = retire_after_s
        self._hosted: dict[Path, _Hosted] = {}  # served files by path
        self._failed: dict[Path, _Stamp] = {}  # refused files, retried when they change
        self._lock = threading.Lock()  # one rescan at a time
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self._retiring: list[threading.Thread] = []
        self.serving = ServingSet(ModelRegistry({}), {})

    # --- lifecycle ----------------------------------------------------------------------------

    def start(self) -> ServingSet:
        """Load the directory once (raising StartupError for a configured default model that
        did not load), then rescan it every ``model_poll_s`` in the background."""
        self.rescan(initial=True)
        if self._config.model_poll_s > 0:
            self._poller = threading.Thread(target=self._poll, name="model-dir-poll", daemon=True)
            self._poller.start()
        return self.serving

    def stop(self, timeout: float) -> None:
        """Stop rescanning, then drain and stop every batcher (within ``timeout`` seconds)."""
        self._stop.set()
        started = time.monotonic()
        if self._poller is not None:
            self._poller.join(timeout)
        with self._lock:
            hosted = list(self._hosted.values())
        for thread in self._retiring:
            thread.join(max(timeout - (time.monotonic() - started), 0.1))
        for entry in hosted:
            if not entry.batcher.stop(timeout=max(timeout - (time.monotonic() - started), 0.1)):
                logger.warning("batcher %s did not stop in time", entry.batcher.name)

    def _poll(self) -> None:
        while not self._stop.wait(self._config.model_poll_s):
            try:
                self.rescan()
            except Exception:  # a bug here must not end the polling
                logger.exception("rescanning %s failed", self._directory)

    # --- scanning -----------------------------------------------------------------------------

    def _stamps(self) -> dict[Path, _Stamp]:
        if not self._directory.is_dir():
            return {}
        stamps = {}
        paths = [*self._directory.glob("*.safetensors"), *self._directory.glob(f"*{COMPOSITE_SUFFIX}")]
        for path in sorted(paths):
            try:
                stat = path.stat()
            except OSError:  # removed between glob and stat
                continue
            stamp: _Stamp = (stat.st_mtime_ns, stat.st_size)
            if path.name.endswith(COMPOSITE_SUFFIX):
                stamp += _named_files_stamp(path)
            stamps[path] = stamp
        return stamps

    def rescan(self, *, initial: bool = False) -> bool:
        """Bring the served set in line with the directory; True when it changed."""
        with self._lock:
            if initial and not self._directory.is_dir():
                logger.warning("model directory %s does not exist: serving no models", self._directory)
            stamps = self._stamps()
            hosted = dict(self._hosted)
            changed = False
            for path in [p for p in hosted if p not in stamps]:
                logger.info("model %s: %s was removed; unloading it", hosted[path].model.id, path)
                self._retire(hosted.pop(path))
                changed = True
            for path, stamp in stamps.items():
                if (path in hosted and hosted[path].stamp == stamp) or self._failed.get(path) == stamp:
                    continue
                entry = self._load(path, stamp)
                if entry is None:
                    self._failed[path] = stamp
                    if path in hosted:
                        logger.error("model %s: keeping the version loaded before from %s",
                                     hosted[path].model.id, path)
                    continue
                self._failed.pop(path, None)
                if path in hosted:
                    old = hosted[path].model
                    logger.info("model %s: %s changed; version %s replaces %s",
                                entry.model.id, path, entry.model.version, old.version)
                    self._retire(hosted[path])
                hosted[path] = entry
                changed = True
            for path in [p for p in self._failed if p not in stamps]:
                del self._failed[path]
            if not changed and not initial:
                return False
            self._hosted = hosted
            self.serving = self._serving_set(hosted, initial=initial)
        self._on_swap(self.serving)
        return True

    def _load(self, path: Path, stamp: _Stamp) -> _Hosted | None:
        """Load, check and warm up one file; None (logged) when it is refused."""
        try:
            if path.name.endswith(COMPOSITE_SUFFIX):
                config = self._config
                composite = load_composite(
                    path, device=self._device, dtype=torch.float32,
                    chunk_samples=config.chunk_samples, jacobian_chunk_samples=config.jacobian_chunk_samples,
                    workers=config.compute_workers, compute_path=config.compute_path)
                model = ServedModel.from_composite(composite, self._device)
            else:
                checkpoint = load_checkpoint(path, device=self._device, dtype=torch.float32)
                model = ServedModel.from_checkpoint(checkpoint, self._device)
            evaluator = self._evaluator(model)
            probe(model, evaluator)
            # the scene culler (its FK, its compiled library) now, not in the first scene call
            culling.culler_for(model)
        except (CheckpointError, ServiceError) as exc:
            logger.error("refusing checkpoint %s: %s", path, getattr(exc, "message", exc))
            return None
        config = self._config
        batcher = Batcher(
            model.id,
            evaluator,
            max_batch_samples=config.max_batch_samples,
            max_delay_s=config.max_delay_us * 1e-6,
            max_queue_samples=config.max_queue_samples,
            max_queue_requests=config.max_queue_requests,
            observer=self._metrics.observer(model.id),
            intra_op_threads=evaluator.caller_intra_op_threads,
        ).start()
        logger.info(
            "loaded model %s version %s (%s, %d joints, %d links) from %s on %s: %s compute path "
            "(kernel: %s), %d worker thread(s), chunks of %d (derivatives %d) samples; %s",
            model.id, model.version, model.architecture, model.n_joints, model.n_links, path,
            self._device, evaluator.compute_path, evaluator.values_kernel, evaluator.workers,
            evaluator.chunk_samples, evaluator.jacobian_chunk_samples,
            _describe_box(evaluator),
        )
        return _Hosted(path, stamp, model, evaluator, batcher)

    def _evaluator(self, model: ServedModel) -> compute.Evaluator:
        config = self._config
        observer = self._metrics.observer(model.id)
        far_field = None
        # a composite's parts hold their own; a plain model's only with --far-field
        if isinstance(model.checkpoint, Checkpoint) and config.far_field:
            try:
                far_field = far_field_of(model.checkpoint, dtype=torch.float32, device=self._device)
            except ValueError as exc:
                raise CheckpointError(f"its link_bounds do not fit its robot: {exc}") from exc
        return compute.Evaluator(
            model.network,
            chunk_samples=config.chunk_samples,
            jacobian_chunk_samples=config.jacobian_chunk_samples,
            compute_path=config.compute_path,
            workers=config.compute_workers,
            domain=model.checkpoint.domain,
            far_field=far_field,
            on_beyond_box=observer.beyond_box,
            on_nonfinite=observer.nonfinite,
        )

    def _serving_set(self, hosted: dict[Path, _Hosted], *, initial: bool) -> ServingSet:
        """The set to serve: one file per model id (duplicates refused, see the module doc)."""
        by_id: dict[str, list[_Hosted]] = {}
        for entry in hosted.values():
            by_id.setdefault(entry.model.id, []).append(entry)
        chosen: dict[str, _Hosted] = {}
        for model_id, entries in by_id.items():
            if len(entries) == 1:
                chosen[model_id] = entries[0]
                continue
            own_names = (f"{model_id}.safetensors", f"{model_id}{COMPOSITE_SUFFIX}")
            named = [e for e in entries if e.path.name in own_names]
            paths = ", ".join(str(e.path) for e in entries)
            if named:
                chosen[model_id] = named[0]
                logger.error("model id %r is claimed by %s: serving %s, refusing the others",
                             model_id, paths, named[0].path)
            else:
                logger.error("model id %r is claimed by %s and none is named %s.safetensors: "
                             "refusing all of them (either could be the wrong model)",
                             model_id, paths, model_id)
        default_id = self._default_id
        if default_id and default_id not in chosen:
            if initial:
                raise StartupError(
                    f"default model {default_id!r} is not loaded; loaded: {sorted(chosen) or 'none'}"
                )
            logger.error("default model %s is no longer loaded: requests without a model_id "
                         "get NOT_FOUND until it is back", default_id)
        if initial and not chosen:
            if self._config.allow_no_models:
                health_note = "health SERVING (allow_no_models)"
            else:
                health_note = "health NOT_SERVING until one loads"
                health_note += "" if self._config.model_poll_s else " (never: polling is off)"
            logger.warning("no model loaded from %s: serving no models; %s", self._directory, health_note)
        for model_id, entry in chosen.items():
            self._metrics.model_loaded(model_id, entry.model.version)
        registry = ModelRegistry({k: e.model for k, e in chosen.items()}, default_id, require_default=False)
        return ServingSet(registry, {k: e.batcher for k, e in chosen.items()})

    def _retire(self, entry: _Hosted) -> None:
        """Stop ``entry``'s batcher once in-flight calls have had time to submit to it; it
        answers everything queued first."""
        self._metrics.model_unloaded(entry.model.id, entry.model.version)

        def retire() -> None:
            self._stop.wait(self._retire_after_s)
            entry.batcher.stop(timeout=self._config.grace_s)

        thread = threading.Thread(target=retire, name=f"retire-{entry.model.id}", daemon=True)
        thread.start()
        self._retiring = [t for t in self._retiring if t.is_alive()] + [thread]


def _named_files_stamp(path: Path) -> _Stamp:
    """(st_mtime_ns, st_size) of every checkpoint a composite description names, in order
    (-1, -1 for one that is missing or unreadable; a description that does not parse: ())."""
    import json

    try:
        data = json.loads(path.read_text())
        names = [data["arm"]["checkpoint"], *(chain["checkpoint"] for chain in data["chains"])]
    except (OSError, ValueError, KeyError, TypeError):
        return ()
    stamp: list[int] = []
    for name in names:
        try:
            stat = (path.parent / str(name)).stat()
            stamp += [stat.st_mtime_ns, stat.st_size]
        except OSError:
            stamp += [-1, -1]
    return tuple(stamp)


def _describe_box(evaluator: compute.Evaluator) -> str:
    """For the start-up log: what the server does with points beyond a model's trained box."""
    bounded = evaluator.bounded
    if not isinstance(bounded, BoundedNetwork):
        return "each part held to its own trained box (rndf.bounded)"
    if bounded.domain is None:
        return "no trained box recorded: every point evaluated by the network"
    box = " x ".join(f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(bounded.domain.lower, bounded.domain.upper,
                                                               strict=True))
    beyond = ("its box bound, going over to its links' bounding spheres within 5 cm"
              if bounded.far_field is not None else "its box bound")
    return f"points beyond the trained box {box} m answered by {beyond} (rndf.bounded)"
