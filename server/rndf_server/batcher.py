"""Dynamic batching: one worker thread per model turns many small requests into few
large forward passes.

Policy (per model):

1. ``submit`` puts a work item in a bounded queue (at most ``max_queue_samples`` samples and
   ``max_queue_requests`` items waiting; beyond that ``QueueFull`` at once) and returns a
   ``concurrent.futures.Future``, so a gRPC thread only waits.
2. The worker takes the oldest item, then keeps taking until the batch holds
   ``max_batch_samples`` samples or ``max_delay_s`` has passed since that first item was
   queued. With ``max_delay_s`` 0 (the server's default) batching is greedy: a pass takes
   what is queued at that moment, so a lone request starts at once and the requests that
   arrive while a pass runs share the next one.
3. Items whose deadline has passed, or whose future was cancelled, are dropped before any
   compute (``DeadlineExceeded`` on the future); an item whose deadline passes, or whose
   caller goes away (``is_active()`` false: the client cancelled), between the passes of a
   large item is dropped there too, so abandoned work stops within one pass.
4. Items of one ``kind`` (which derivatives they need) share passes: their sample ranges are
   concatenated into passes of at most ``max_batch_samples`` (a large item spans several
   passes, a pass may hold pieces of many items), each evaluated by one ``evaluate(kind,
   q, p)`` call; outputs are split back by range, after checking that they have exactly
   one row per sample.
5. ``submit(..., inline=True)`` (unary calls, whose thread would only wait) runs the item
   in the calling thread when no pass is running and nothing is queued, with greedy
   batching only: the same pass the worker would run, without the two thread hand-offs
   (about 0.2 ms of a 1,000-sample call). Items submitted meanwhile queue for the worker,
   which starts once that pass is done. One pass runs at a time either way.
6. ``stop`` refuses new items (``Unavailable``), lets the worker finish everything queued
   (and any inline pass), and joins it.

Knows nothing of gRPC: work items follow the ``Work`` protocol of ``compute.py``.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import Tensor

from rndf_server.errors import Cancelled, DeadlineExceeded, QueueFull, ServiceError, Unavailable
from rndf_server.logs import log_every

__all__ = ["BatchMismatch", "BatchObserver", "Batcher", "Work"]

logger = logging.getLogger(__name__)


class Work(Protocol):
    """A request as a flat range of samples (see compute.DistanceWork)."""

    n_samples: int
    kind: Hashable

    def inputs(self, start: int, stop: int) -> tuple[Tensor, Tensor]: ...  # q (k, m), p (k, 3)
    def accept(self, start: int, stop: int, outputs: Any) -> None: ...
    def result(self) -> Any: ...


class BatchObserver(Protocol):
    """Hooks for metrics; every method must be cheap and must not raise."""

    def queued(self, seconds: float) -> None: ...  # one item's wait from submit to compute
    def batch(self, samples: int) -> None: ...  # one forward pass of ``samples`` samples
    def depth(self, samples: int) -> None: ...  # samples waiting in the queue now


class _NoObserver:
    def queued(self, seconds: float) -> None:
        pass

    def batch(self, samples: int) -> None:
        pass

    def depth(self, samples: int) -> None:
        pass


class BatchMismatch(ServiceError):
    """A pass returned a number of rows other than its number of samples (a bug)."""


@dataclass(eq=False)
class _Item:
    work: Work
    future: Future
    deadline: float | None  # time.monotonic() seconds, None = no deadline
    queued_at: float
    next_start: int = 0  # samples before this have been put in a pass
    accepted: int = 0  # samples whose outputs came back
    failed: bool = field(default=False)
    is_active: Callable[[], bool] | None = None  # False once the caller has gone away

    def expired(self, now: float) -> bool:
        return self.deadline is not None and now >= self.deadline

    def abandoned(self) -> bool:
        return self.is_active is not None and not self.is_active()


_Evaluate = Callable[[Hashable, Tensor, Tensor], Any]


class Batcher:
    """One model's queue and worker thread.

    Args:
        name: for logs and the thread's name (the model id).
        evaluate: ``evaluate(kind, q (K, m), p (K, 3)) -> outputs``, a tuple of tensors (or
            None) each with K rows, with a ``rows(start, stop)`` method (compute.Outputs).
        max_batch_samples: samples per forward pass.
        max_delay_s: how long a batch stays open after its first item was queued.
        max_queue_samples, max_queue_requests: queue bounds; beyond them QueueFull.
        observer: metrics hooks.
        intra_op_threads: torch intra-op threads of the worker thread (None: torch's
            default). 1 for an evaluator that runs its own worker threads: the worker
            thread's own ops (concatenating, gathering, splitting) are small, and an
            OpenMP team there keeps spinning for a while after each op, on the cores that
            the evaluator's threads need (1,000 samples took 2.3 instead of 1.3 ms).
    """

    def __init__(
        self,
        name: str,
        evaluate: _Evaluate,
        *,
        max_batch_samples: int = 65536,
        max_delay_s: float = 0.0,
        max_queue_samples: int = 4 * 2**20,
        max_queue_requests: int = 4096,
        observer: BatchObserver | None = None,
        intra_op_threads: int | None = None,
    ) -> None:
        self.name = name
        self._evaluate = evaluate
        self.max_batch_samples = max_batch_samples
        self.max_delay_s = max_delay_s
        self.max_queue_samples = max_queue_samples
        self.max_queue_requests = max_queue_requests
        self._observer = observer or _NoObserver()
        self.intra_op_threads = intra_op_threads
        self._queue: collections.deque[_Item] = collections.deque()
        self._queued_samples = 0
        self._busy = False  # a pass is running (the worker's or an inline one)
        self._cond = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._loop, name=f"batcher-{name}", daemon=True)

    # ------------------------------------------------------------------ client side
    def start(self) -> Batcher:
        self._thread.start()
        return self

    def submit(
        self,
        work: Work,
        deadline: float | None = None,
        *,
        inline: bool = False,
        is_active: Callable[[], bool] | None = None,
    ) -> Future:
        """Queue ``work``; its future gets ``work.result()`` or a ServiceError.

        ``deadline`` is a time.monotonic() time. Raises QueueFull (queue at its bounds) or
        Unavailable (stopping) at once instead of queueing. ``inline``: compute it in this
        thread if the batcher is idle (greedy batching only); the future is then done on
        return. ``is_active``: called before each pass of the item; once it returns False
        (the client cancelled or went away) the rest of the item is not computed and its
        future fails with Cancelled.
        """
        future: Future = Future()
        if work.n_samples == 0:  # nothing to compute: answer without queueing
            future.set_running_or_notify_cancel()
            future.set_result(work.result())
            return future
        with self._cond:
            if self._closing:
                raise Unavailable("the server is draining; retry on another replica")
            if len(self._queue) >= self.max_queue_requests:
                raise QueueFull(
                    f"model {self.name}: {len(self._queue)} requests already queued "
                    f"(limit {self.max_queue_requests}); back off and retry"
                )
            # An item alone may exceed max_queue_samples (max_request_samples bounds it).
            if self._queue and self._queued_samples + work.n_samples > self.max_queue_samples:
                raise QueueFull(
                    f"model {self.name}: {self._queued_samples} samples already queued, "
                    f"{work.n_samples} more would pass the limit of {self.max_queue_samples}; "
                    "back off and retry"
                )
            item = _Item(work, future, deadline, time.monotonic(), is_active=is_active)
            run_here = inline and self.max_delay_s <= 0 and not self._busy and not self._queue
            if run_here:
                self._busy = True
            else:
                self._queue.append(item)
                self._queued_samples += work.n_samples
                self._observer.depth(self._queued_samples)
                self._cond.notify_all()
        if run_here:
            try:
                self._use_intra_op_threads()
                self._process_safely([item])
            finally:
                with self._cond:
                    self._busy = False
                    if self._queue or self._closing:  # the worker waits for these only:
                        self._cond.notify_all()  # waking it for nothing costs a call ~50 us
        return future

    def stop(self, timeout: float | None = None) -> bool:
        """Refuse new work, finish what is queued, join the worker. False if it outlived
        ``timeout`` seconds (it is a daemon thread: it cannot keep the process up)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def queued_samples(self) -> int:
        with self._cond:
            return self._queued_samples

    # ------------------------------------------------------------------ worker side
    def _take_batch(self) -> list[_Item] | None:
        """Block for the first item (and for an inline pass to end), then gather until
        full or the delay has passed. None when stopping with an empty queue."""
        with self._cond:
            while not self._queue or self._busy:
                if self._closing and not self._queue and not self._busy:
                    return None
                self._cond.wait()
            batch = [self._queue.popleft()]
            samples = batch[0].work.n_samples
            close_at = batch[0].queued_at + self.max_delay_s
            while samples < self.max_batch_samples:
                if not self._queue:
                    remaining = close_at - time.monotonic()
                    if remaining <= 0 or self._closing:
                        break
                    self._cond.wait(remaining)
                    continue
                item = self._queue.popleft()
                batch.append(item)
                samples += item.work.n_samples
            self._queued_samples -= sum(item.work.n_samples for item in batch)
            self._observer.depth(self._queued_samples)
            self._busy = True
        return batch

    def _use_intra_op_threads(self) -> None:
        """Give the calling thread (the worker, or a thread computing inline) the intra-op
        threads asked for; torch keeps the setting per thread."""
        if self.intra_op_threads is not None and torch.get_num_threads() != self.intra_op_threads:
            torch.set_num_threads(self.intra_op_threads)

    def _loop(self) -> None:
        self._use_intra_op_threads()
        while (batch := self._take_batch()) is not None:
            try:
                self._process_safely(batch)
            finally:
                with self._cond:
                    self._busy = False
        logger.debug("batcher %s stopped", self.name)

    def _process_safely(self, batch: list[_Item]) -> None:
        try:
            self._process(batch)
        except Exception:  # a bug here must not kill the thread: fail the batch instead
            logger.exception("batcher %s: batch failed", self.name)
            for item in batch:
                self._fail(item, ServiceError("internal error while computing"))

    def _claim(self, item: _Item, now: float) -> bool:
        """Start ``item`` unless cancelled or expired (failing it then)."""
        if not item.future.set_running_or_notify_cancel():
            return False  # cancelled by the client while queued
        self._observer.queued(now - item.queued_at)
        if item.abandoned():
            self._fail(item, Cancelled("the call was cancelled before compute"))
            return False
        if item.expired(now):
            self._fail(
                item,
                DeadlineExceeded(
                    f"deadline passed after {now - item.queued_at:.3f} s in the queue, before compute"
                ),
            )
            return False
        return True

    def _process(self, batch: list[_Item]) -> None:
        now = time.monotonic()
        live = [item for item in batch if self._claim(item, now)]
        by_kind: dict[Hashable, list[_Item]] = {}
        for item in live:
            by_kind.setdefault(item.work.kind, []).append(item)
        for kind, items in by_kind.items():
            pending = collections.deque(items)
            while pending:
                segments = self._next_pass(pending)
                if segments:
                    self._run_pass(kind, segments)

    def _next_pass(self, pending: collections.deque[_Item]) -> list[tuple[_Item, int, int]]:
        """Up to max_batch_samples samples from the front of ``pending``: (item, start, stop)."""
        segments: list[tuple[_Item, int, int]] = []
        room = self.max_batch_samples
        now = time.monotonic()
        while pending and room > 0:
            item = pending[0]
            if item.failed:
                pending.popleft()
                continue
            if item.expired(now):  # a large item can expire between its passes
                self._fail(item, DeadlineExceeded("deadline passed during compute"))
                pending.popleft()
                continue
            if item.next_start > 0 and item.abandoned():  # cancelled between its passes
                self._fail(item, Cancelled("the call was cancelled during compute"))
                pending.popleft()
                continue
            take = min(item.work.n_samples - item.next_start, room)
            segments.append((item, item.next_start, item.next_start + take))
            item.next_start += take
            room -= take
            if item.next_start == item.work.n_samples:
                pending.popleft()
        return segments

    def _run_pass(self, kind: Hashable, segments: list[tuple[_Item, int, int]]) -> None:
        n = sum(stop - start for _, start, stop in segments)
        try:
            inputs = [item.work.inputs(start, stop) for item, start, stop in segments]
            if len(inputs) == 1:  # one piece: no copy
                q, p = inputs[0]
            else:
                q = torch.cat([qi for qi, _ in inputs])  # (n, m)
                p = torch.cat([pi for _, pi in inputs])  # (n, 3)
            outputs = self._evaluate(kind, q, p)
            rows = {t.shape[0] for t in outputs if t is not None}
            if rows != {n}:
                raise BatchMismatch(f"a pass of {n} samples returned outputs with {sorted(rows)} rows")
        except ServiceError as exc:  # an answer refused on purpose (e.g. non-finite outputs)
            log_every(logger, (self.name, type(exc).__name__), logging.ERROR,
                      "batcher %s: a %d-sample pass failed: %s", self.name, n, exc.message)
            for item, _, _ in segments:
                self._fail(item, exc)
            return
        except Exception as exc:
            logger.exception("batcher %s: a %d-sample pass failed", self.name, n)
            error = exc if isinstance(exc, ServiceError) else ServiceError("internal error while computing")
            for item, _, _ in segments:
                self._fail(item, error)
            return
        self._observer.batch(n)
        offset = 0
        for item, start, stop in segments:
            size = stop - start
            if not item.failed:
                try:
                    # the whole pass is this piece (a lone request): no slicing
                    piece = outputs if size == n else outputs.rows(offset, offset + size)
                    item.work.accept(start, stop, piece)
                    item.accepted += size
                    if item.accepted == item.work.n_samples:
                        item.future.set_result(item.work.result())
                except Exception:
                    logger.exception("batcher %s: splitting results failed", self.name)
                    self._fail(item, ServiceError("internal error while splitting results"))
            offset += size
        if offset != n:  # the segments' sizes must add up to the pass
            raise BatchMismatch(f"split {offset} of {n} samples")

    @staticmethod
    def _fail(item: _Item, error: Exception) -> None:
        if not item.failed and not item.future.done():
            item.failed = True
            item.future.set_exception(error)
