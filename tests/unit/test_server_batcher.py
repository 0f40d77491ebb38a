"""The dynamic batcher with a fake network: batching, splitting, deadlines, bounds, stop."""

from __future__ import annotations

import threading
import time

import pytest
import torch

from rndf_server.batcher import Batcher
from rndf_server.compute import Outputs
from rndf_server.errors import DeadlineExceeded, QueueFull, ServiceError, Unavailable


class FakeWork:
    """n samples whose q rows are ``offset + arange(n)``; the fake network doubles them."""

    def __init__(self, n: int, offset: float = 0.0, kind: str = "values") -> None:
        self.n_samples, self.kind = n, kind
        self.values = offset + torch.arange(n, dtype=torch.float32)
        self.out = torch.full((n,), float("nan"))

    def inputs(self, start: int, stop: int) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.values[start:stop, None]  # (k, 1)
        return q, torch.zeros(stop - start, 3)

    def accept(self, start: int, stop: int, outputs: Outputs) -> None:
        assert outputs.d.shape == (stop - start, 1)
        self.out[start:stop] = outputs.d[:, 0]

    def result(self) -> torch.Tensor:
        return self.out.clone()


class FakeNetwork:
    """Records every pass; ``gate`` (when set) blocks passes until released."""

    def __init__(self, gate: bool = False, rows_off_by: int = 0) -> None:
        self.passes: list[tuple[str, int, list[float]]] = []
        self.entered = threading.Event()
        self.release = threading.Event()
        if not gate:
            self.release.set()
        self.rows_off_by = rows_off_by

    def __call__(self, kind, q, p) -> Outputs:
        self.passes.append((kind, q.shape[0], q[:, 0].tolist()))
        self.entered.set()
        assert self.release.wait(5)
        d = 2 * q[: q.shape[0] + self.rows_off_by]  # (K, 1)
        return Outputs(d, None, None)


class Recording(FakeNetwork):
    """Also records, per pass, the thread it ran on and that thread's torch intra-op threads."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.threads: list[threading.Thread] = []
        self.intra_op: list[int] = []

    def __call__(self, kind, q, p) -> Outputs:
        self.threads.append(threading.current_thread())
        self.intra_op.append(torch.get_num_threads())
        return super().__call__(kind, q, p)


@pytest.fixture
def make_batcher():
    made: list[Batcher] = []

    def make(network, **kwargs) -> Batcher:
        kwargs.setdefault("max_delay_s", 0.0)
        batcher = Batcher("fake", network, **kwargs).start()
        made.append(batcher)
        return batcher

    yield make
    for batcher in made:
        batcher.stop(timeout=5)


def test_requests_queued_together_share_one_pass_and_get_their_own_rows(make_batcher):
    network = FakeNetwork()
    batcher = make_batcher(network, max_delay_s=0.5, max_batch_samples=30)
    works = [FakeWork(3, offset=100 * i) for i in range(10)]
    futures = [batcher.submit(w) for w in works]
    results = [f.result(timeout=5) for f in futures]
    assert [size for _, size, _ in network.passes] == [30]  # full at 30: no waiting out the delay
    for work, result in zip(works, results, strict=True):
        torch.testing.assert_close(result, 2 * work.values)


def test_large_request_spans_passes_and_passes_mix_requests(make_batcher):
    network = FakeNetwork(gate=True)
    batcher = make_batcher(network, max_batch_samples=8, max_delay_s=0.05)
    first = batcher.submit(FakeWork(1, offset=-1))  # occupies the worker while the rest queue
    assert network.entered.wait(5)
    works = [FakeWork(5, offset=100), FakeWork(9, offset=200), FakeWork(2, offset=300)]
    futures = [batcher.submit(w) for w in works]
    network.release.set()
    first.result(timeout=5)
    for work, future in zip(works, futures, strict=True):
        torch.testing.assert_close(future.result(timeout=5), 2 * work.values)
    # the batch closes once full (5 + 9 >= 8); the 2-sample request starts the next one
    assert [size for _, size, _ in network.passes] == [1, 8, 6, 2]
    assert network.passes[1][2] == [100, 101, 102, 103, 104, 200, 201, 202]  # one pass, two requests


def test_kinds_are_never_mixed_in_a_pass(make_batcher):
    network = FakeNetwork()
    batcher = make_batcher(network, max_delay_s=0.1, max_batch_samples=100)
    a, b = FakeWork(4, kind="values"), FakeWork(4, kind="jacobian")
    fa, fb = batcher.submit(a), batcher.submit(b)
    fa.result(timeout=5), fb.result(timeout=5)
    assert sorted((kind, size) for kind, size, _ in network.passes) == [("jacobian", 4), ("values", 4)]


def test_expired_requests_are_dropped_before_compute(make_batcher):
    network = FakeNetwork(gate=True)
    batcher = make_batcher(network)
    blocker = batcher.submit(FakeWork(1, offset=-1))
    assert network.entered.wait(5)
    late = batcher.submit(FakeWork(3, offset=500), deadline=time.monotonic() + 0.01)
    on_time = batcher.submit(FakeWork(2, offset=600), deadline=time.monotonic() + 30)
    time.sleep(0.05)
    network.release.set()
    blocker.result(timeout=5)
    with pytest.raises(DeadlineExceeded):
        late.result(timeout=5)
    torch.testing.assert_close(on_time.result(timeout=5), torch.tensor([1200.0, 1202.0]))
    computed = [v for _, _, values in network.passes for v in values]
    assert 500 not in computed  # the late request never reached the network


def test_cancelled_requests_are_skipped(make_batcher):
    network = FakeNetwork(gate=True)
    batcher = make_batcher(network)
    batcher.submit(FakeWork(1, offset=-1))
    assert network.entered.wait(5)
    cancelled = batcher.submit(FakeWork(3, offset=500))
    assert cancelled.cancel()
    network.release.set()
    kept = batcher.submit(FakeWork(1, offset=7))
    assert kept.result(timeout=5).tolist() == [14.0]
    assert all(500 not in values for _, _, values in network.passes)


def test_full_queue_is_refused_at_once(make_batcher):
    network = FakeNetwork(gate=True)
    batcher = make_batcher(network, max_queue_requests=2, max_queue_samples=10)
    running = batcher.submit(FakeWork(1))
    assert network.entered.wait(5)  # taken off the queue by the worker
    queued = [batcher.submit(FakeWork(4)), batcher.submit(FakeWork(4))]
    with pytest.raises(QueueFull, match="requests already queued"):
        batcher.submit(FakeWork(1))
    assert batcher.queued_samples == 8
    network.release.set()
    for future in [running, *queued]:
        future.result(timeout=5)
    network = FakeNetwork(gate=True)
    batcher = make_batcher(network, max_queue_samples=10)
    batcher.submit(FakeWork(1))
    assert network.entered.wait(5)
    batcher.submit(FakeWork(6))
    with pytest.raises(QueueFull, match="samples already queued"):
        batcher.submit(FakeWork(5))
    network.release.set()


def test_outputs_that_do_not_match_inputs_fail_the_pass(make_batcher):
    batcher = make_batcher(FakeNetwork(rows_off_by=-1))
    future = batcher.submit(FakeWork(4))
    with pytest.raises(ServiceError, match="returned outputs with"):
        future.result(timeout=5)
    # the worker survives
    assert make_batcher(FakeNetwork()).submit(FakeWork(2)).result(timeout=5).tolist() == [0.0, 2.0]


def test_a_failing_network_fails_its_requests_and_the_worker_goes_on(make_batcher):
    calls = []

    def flaky(kind, q, p):
        calls.append(q.shape[0])
        if len(calls) == 1:
            raise RuntimeError("boom")
        return Outputs(2 * q, None, None)

    batcher = make_batcher(flaky)
    with pytest.raises(ServiceError, match="internal error"):
        batcher.submit(FakeWork(2)).result(timeout=5)
    assert batcher.submit(FakeWork(2, offset=1)).result(timeout=5).tolist() == [2.0, 4.0]


def test_stop_finishes_queued_work_then_refuses(make_batcher):
    network = FakeNetwork(gate=True)
    batcher = make_batcher(network)
    futures = [batcher.submit(FakeWork(2, offset=10 * i)) for i in range(5)]
    assert network.entered.wait(5)
    threading.Timer(0.05, network.release.set).start()
    assert batcher.stop(timeout=5)
    assert all(f.done() and f.exception() is None for f in futures)
    with pytest.raises(Unavailable):
        batcher.submit(FakeWork(1))


def test_empty_work_is_answered_without_the_worker(make_batcher):
    network = FakeNetwork()
    future = make_batcher(network).submit(FakeWork(0))
    assert future.done() and future.result().shape == (0,)
    assert network.passes == []


def test_inline_submit_computes_in_the_calling_thread_when_idle(make_batcher):
    network = Recording()
    batcher = make_batcher(network)
    work = FakeWork(4, offset=1.0)
    future = batcher.submit(work, inline=True)
    assert future.done()  # computed before submit returned
    torch.testing.assert_close(future.result(), 2 * work.values)
    assert network.threads == [threading.current_thread()]
    future = batcher.submit(FakeWork(4))  # not inline: the worker computes it
    future.result(timeout=5)
    assert network.threads[-1] is not threading.current_thread()


def test_requests_during_an_inline_pass_queue_for_the_next_pass(make_batcher):
    network = FakeNetwork(gate=True)
    batcher = make_batcher(network)
    first = FakeWork(2)
    inline = threading.Thread(target=lambda: batcher.submit(first, inline=True))
    inline.start()
    assert network.entered.wait(5)  # the inline pass runs (and blocks) in that thread
    waiting = [batcher.submit(FakeWork(3, offset=10 * i), inline=True) for i in range(1, 4)]
    assert not any(f.done() for f in waiting)  # busy: queued, not run inline, not run alongside
    assert len(network.passes) == 1
    network.release.set()
    inline.join(5)
    for future in waiting:
        future.result(timeout=5)
    # one pass at a time: the three queued requests shared the worker's next pass
    assert [size for _, size, _ in network.passes] == [2, 9]


def test_stop_waits_for_an_inline_pass(make_batcher):
    network = FakeNetwork(gate=True)
    batcher = make_batcher(network)
    work = FakeWork(2, offset=3.0)
    inline = threading.Thread(target=lambda: batcher.submit(work, inline=True))
    inline.start()
    assert network.entered.wait(5)
    threading.Timer(0.1, network.release.set).start()
    assert batcher.stop(timeout=5)
    torch.testing.assert_close(work.out, 2 * work.values)  # the pass had ended
    inline.join(5)


def test_inline_needs_greedy_batching(make_batcher):
    """With a batching window the request waits for company instead."""
    network = FakeNetwork()
    batcher = make_batcher(network, max_delay_s=0.05)
    future = batcher.submit(FakeWork(2), inline=True)
    assert not future.done()
    future.result(timeout=5)


def test_the_worker_thread_takes_its_intra_op_threads(make_batcher):
    network = Recording()
    before = torch.get_num_threads()
    batcher = make_batcher(network, intra_op_threads=1)
    batcher.submit(FakeWork(2)).result(timeout=5)
    assert network.intra_op == [1]
    assert torch.get_num_threads() == before  # this thread's own setting is untouched


def test_an_inline_pass_runs_with_the_batchers_intra_op_threads(make_batcher):
    network = Recording()
    batcher = make_batcher(network, intra_op_threads=1)
    caller = threading.Thread(target=lambda: batcher.submit(FakeWork(2), inline=True))  # not this thread:
    caller.start()  # the setting stays with the thread that computed
    caller.join(5)
    assert network.threads == [caller] and network.intra_op == [1]
