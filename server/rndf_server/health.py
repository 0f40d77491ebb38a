"""grpc.health.v1 for the server: Check and Watch, with a drain that the server controls.

Why not grpcio-health-checking's ``HealthServicer``: it sends every Watch response while
holding its one lock, and gRPC Python's send waits until the server's polling thread has
written it. When the connection closes at that moment (max_connection_age, a client gone),
the polling thread runs the call's close callback, which needs the same lock: the polling
thread waits for the lock, the lock's holder waits for the polling thread, and the whole
server stops answering, shutdown included. Every SDK channel opens a Watch on each new
connection (client-side health checking), so this is met in normal use. Here the lock only
guards the tables; no response is sent while it is held, and a close callback never waits
for a send.

Each Watch sends the service's *current* status at the time of the send (not the value that
triggered it), under that Watch's own lock, so that two changes racing never leave a
client with the older one; a status already sent is not sent again.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

__all__ = ["DrainingHealthServicer"]

_Status = health_pb2.HealthCheckResponse
SendResponse = Callable[[_Status | None], None]  # gRPC's non-blocking stream callback; None ends the call


class _Watch:
    """One open Watch call: the statuses it was sent, and whether it has ended."""

    def __init__(self, service: str, send: SendResponse) -> None:
        self.service = service
        self._send = send
        self._lock = threading.Lock()  # orders this call's sends; never held with the table lock
        self._last: int | None = None
        self._ended = False

    def offer(self, current: Callable[[str], int]) -> None:
        """Send the service's current status if it differs from the last one sent."""
        with self._lock:
            if self._ended:
                return
            status = current(self.service)
            if status != self._last:
                self._last = status
                self._send(_Status(status=status))

    def end(self) -> None:
        """End the call (status OK); nothing is sent after."""
        with self._lock:
            if not self._ended:
                self._ended = True
                self._send(None)

    def forget(self) -> None:
        """The call has ended on the client's side: send nothing more."""
        self._ended = True  # a plain store: the close callback must never wait for a send


class DrainingHealthServicer(health_pb2_grpc.HealthServicer):
    """grpc.health.v1 whose status follows the server: every service starts NOT_SERVING;
    ``serve`` turns them SERVING or NOT_SERVING; ``enter_graceful_shutdown`` makes them
    NOT_SERVING for good (later ``serve`` calls are ignored); ``end_watches`` ends every open
    Watch (status OK) and every Watch opened after it at its first response, so that no
    health stream holds the shutdown for its grace period.

    Check for a service not served answers NOT_FOUND; Watch for one answers SERVICE_UNKNOWN
    and stays open (the health protocol's rules).
    """

    def __init__(self, services: tuple[str, ...] = ("",)) -> None:
        self._lock = threading.Lock()  # guards the tables below; held for no send
        self._status: dict[str, int] = {name: _Status.NOT_SERVING for name in services}
        self._watches: set[_Watch] = set()
        self._shutting_down = False
        self._watches_ended = False

    # --- the server's side ---------------------------------------------------------------

    def set(self, service: str, status: int) -> None:
        """Set one service's status (ignored once the drain has begun) and tell its watchers."""
        with self._lock:
            if self._shutting_down:
                return
            self._status[service] = status
        self._offer_all()

    def serve(self, serving: bool) -> None:
        """Every service SERVING (or NOT_SERVING); ignored once the drain has begun."""
        status = _Status.SERVING if serving else _Status.NOT_SERVING
        with self._lock:
            if self._shutting_down:
                return
            for name in self._status:
                self._status[name] = status
        self._offer_all()

    def enter_graceful_shutdown(self) -> None:
        """Every service NOT_SERVING from now on, on Check as on Watch."""
        with self._lock:
            self._shutting_down = True
            for name in self._status:
                self._status[name] = _Status.NOT_SERVING
        self._offer_all()

    def end_watches(self) -> None:
        """End every open Watch (status OK), and each one opened later after its first answer."""
        with self._lock:
            self._watches_ended = True
            watches = list(self._watches)
        for watch in watches:
            watch.end()

    def status(self, service: str) -> int | None:
        """The service's status, or None for a service not served."""
        with self._lock:
            return self._status.get(service)

    def _current(self, service: str) -> int:
        status = self.status(service)
        return _Status.SERVICE_UNKNOWN if status is None else status

    def _offer_all(self) -> None:
        with self._lock:
            watches = list(self._watches)
        for watch in watches:
            watch.offer(self._current)

    # --- grpc.health.v1.Health -------------------------------------------------------------

    def Check(self, request: health_pb2.HealthCheckRequest, context: grpc.ServicerContext) -> _Status:
        status = self.status(request.service)
        if status is None:
            context.abort(grpc.StatusCode.NOT_FOUND, f"health: no service named {request.service!r} here")
        return _Status(status=status)

    def Watch(
        self,
        request: health_pb2.HealthCheckRequest,
        context: grpc.ServicerContext,
        send_response_callback: SendResponse | None = None,
    ) -> None:
        if send_response_callback is None:  # only a server without non-blocking streams
            raise RuntimeError("DrainingHealthServicer needs gRPC's non-blocking server streams")
        watch = _Watch(request.service, send_response_callback)
        with self._lock:
            ended = self._watches_ended
            if not ended:
                self._watches.add(watch)

        def on_close() -> None:  # run by gRPC's polling thread: must not wait for a send
            watch.forget()
            with self._lock:
                self._watches.discard(watch)

        if not ended and not context.add_callback(on_close):
            on_close()  # the call had already ended
            return
        watch.offer(self._current)
        if ended:
            watch.end()

    Watch.experimental_non_blocking = True  # type: ignore[attr-defined]  # gRPC passes send_response_callback
