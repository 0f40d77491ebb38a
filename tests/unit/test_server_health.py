"""The server's grpc.health.v1 servicer (rndf_server.health): the health protocol's rules,
the drain, and no deadlock when a call's connection closes while a response is being sent.

The deadlock tests play gRPC Python's part with threads: a send waits until the "polling
thread" has handled the connection's close, and that thread first runs the call's close
callbacks (what gRPC does when max_connection_age or a vanished client ends the call).
"""

from __future__ import annotations

import threading

import grpc
import pytest
from grpc_health.v1 import health_pb2

from rndf_server.health import DrainingHealthServicer

SERVING, NOT_SERVING = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING
UNKNOWN = health_pb2.HealthCheckResponse.SERVICE_UNKNOWN
WAIT_S = 5.0


class Aborted(Exception):
    pass


class FakeContext:
    """The parts of grpc.ServicerContext the servicer uses; ``close`` runs the close callbacks."""

    def __init__(self, closed: bool = False) -> None:
        self.callbacks: list = []
        self.closed = closed
        self.code = None

    def add_callback(self, callback) -> bool:
        if self.closed:
            return False
        self.callbacks.append(callback)
        return True

    def close(self) -> None:
        self.closed = True
        for callback in self.callbacks:
            callback()

    def abort(self, code, details):
        self.code, self.details = code, details
        raise Aborted(details)


class Recorder:
    """A Watch's send_response_callback that keeps what it was sent (None: the call ended)."""

    def __init__(self) -> None:
        self.sent: list = []

    def __call__(self, response) -> None:
        self.sent.append(None if response is None else response.status)


def watch(servicer, service="", context=None):
    recorder, context = Recorder(), context or FakeContext()
    servicer.Watch(health_pb2.HealthCheckRequest(service=service), context, recorder)
    return recorder, context


def test_services_start_not_serving_and_follow_serve():
    servicer = DrainingHealthServicer(services=("", "rndf.v1.RndfService"))
    overall, _ = watch(servicer)
    named, _ = watch(servicer, "rndf.v1.RndfService")
    servicer.serve(True)
    servicer.serve(True)  # no change: nothing more sent
    servicer.serve(False)
    assert overall.sent == named.sent == [NOT_SERVING, SERVING, NOT_SERVING]
    checked = servicer.Check(health_pb2.HealthCheckRequest(service="rndf.v1.RndfService"), FakeContext())
    assert checked.status == NOT_SERVING


def test_unknown_services_follow_the_health_protocol():
    servicer = DrainingHealthServicer()
    context = FakeContext()
    with pytest.raises(Aborted):
        servicer.Check(health_pb2.HealthCheckRequest(service="other"), context)
    assert context.code == grpc.StatusCode.NOT_FOUND and "'other'" in context.details
    recorder, _ = watch(servicer, "other")
    servicer.set("other", SERVING)
    assert recorder.sent == [UNKNOWN, SERVING]


def test_the_drain_is_final_and_ends_watches():
    servicer = DrainingHealthServicer()
    servicer.serve(True)
    before, context = watch(servicer)
    servicer.enter_graceful_shutdown()
    servicer.serve(True)  # ignored from now on
    servicer.set("", SERVING)
    assert servicer.status("") == NOT_SERVING
    servicer.end_watches()
    after, _ = watch(servicer)  # opened during the drain: answered, then ended at once
    assert before.sent == [SERVING, NOT_SERVING, None]
    assert after.sent == [NOT_SERVING, None]
    context.close()  # the client's side closing after the end sends nothing more
    assert before.sent[-1] is None and len(before.sent) == 3


def test_a_watch_whose_call_has_ended_is_not_kept():
    servicer = DrainingHealthServicer()
    recorder, _ = watch(servicer, context=FakeContext(closed=True))
    servicer.serve(True)
    assert recorder.sent == [] and not servicer._watches
    live, context = watch(servicer)
    context.close()
    servicer.serve(False)
    assert live.sent == [SERVING] and not servicer._watches


class SendThatWaitsForThePollingThread:
    """gRPC Python's send: returns once the polling thread has written the message. Here the
    connection closes during the send, so the polling thread first runs the call's close
    callbacks; ``released`` tells whether it got through them within WAIT_S."""

    def __init__(self, context: FakeContext) -> None:
        self.context = context
        self.released: bool | None = None
        self.armed = True

    def __call__(self, response) -> None:
        if response is None or not self.armed:
            return
        self.armed = False
        done = threading.Event()

        def polling_thread():
            self.context.close()
            done.set()

        threading.Thread(target=polling_thread, daemon=True).start()
        self.released = done.wait(WAIT_S)


def test_a_connection_closing_during_a_watchs_first_send_does_not_deadlock():
    """Watch B is open; Watch A's first send meets the close of their shared connection, so
    the polling thread runs B's close callback before it writes A's response."""
    servicer = DrainingHealthServicer()
    _, context_b = watch(servicer)
    send_a = SendThatWaitsForThePollingThread(context_b)
    servicer.Watch(health_pb2.HealthCheckRequest(), FakeContext(), send_a)
    assert send_a.released, "the close callback waited for a lock held across the send"
    assert len(servicer._watches) == 1  # A's
    finished = threading.Event()
    threading.Thread(target=lambda: (servicer.enter_graceful_shutdown(), finished.set()), daemon=True).start()
    assert finished.wait(WAIT_S), "the drain waited for the lock"


def test_a_watch_closed_while_a_status_change_is_sent_does_not_deadlock():
    servicer = DrainingHealthServicer()
    servicer.serve(True)
    context = FakeContext()
    send = SendThatWaitsForThePollingThread(context)
    send.armed = False  # the first response goes through
    servicer.Watch(health_pb2.HealthCheckRequest(), context, send)
    send.armed = True
    finished = threading.Event()
    threading.Thread(target=lambda: (servicer.enter_graceful_shutdown(), finished.set()), daemon=True).start()
    assert finished.wait(2 * WAIT_S) and send.released
    assert not servicer._watches


def test_racing_changes_leave_every_watcher_with_the_latest_status():
    servicer = DrainingHealthServicer()
    recorders = [watch(servicer)[0] for _ in range(4)]
    flips = [threading.Thread(target=servicer.serve, args=(i % 2 == 0,)) for i in range(40)]
    for t in flips:
        t.start()
    for t in flips:
        t.join(WAIT_S)
    final = servicer.status("")
    for recorder in recorders:
        assert recorder.sent[-1] == final
        assert all(a != b for a, b in zip(recorder.sent, recorder.sent[1:]))  # never the same twice
