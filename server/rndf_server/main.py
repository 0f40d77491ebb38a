"""``rndf-server``: serve until SIGTERM, SIGINT or SIGHUP, then drain and exit 0.

    rndf-server --model-dir models/ --address 0.0.0.0:50051 --metrics-port 9464
    rndf-server --processes 2 ...     # two worker processes on one port (rndf_server.processes)

Every flag has an RNDF_* environment variable (see ``rndf-server --help``). Exit codes:
0 after a clean stop, 1 when the server cannot start, 2 for bad flags.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from collections.abc import Callable, Sequence

from rndf_server.app import run_server
from rndf_server.config import config_from_args
from rndf_server.errors import StartupError
from rndf_server.logs import setup_logging
from rndf_server.processes import follow_supervisor, supervise

__all__ = ["main", "run"]

logger = logging.getLogger(__name__)


_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
_POLL_S = 0.1  # how often the main thread looks for a received signal


def _install_signal_handlers(received: list[int]) -> Callable[[], None]:
    """SIGTERM, SIGINT and SIGHUP append their number to ``received``; returns a function
    restoring the old handlers. Signals can only be handled on the main thread; elsewhere
    nothing is installed.

    The handler does nothing else: it runs on the main thread between two bytecodes,
    possibly while that thread holds a lock (an Event's, a logging handler's), so taking
    any lock there can deadlock (it did: ``stop.set()`` waited on the lock of the
    ``stop.wait`` it had interrupted). ``list.append`` takes no lock.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handle(signum: int, _frame: object) -> None:
        received.append(signum)

    previous = {sig: signal.signal(sig, handle) for sig in _STOP_SIGNALS}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore


def main(
    argv: Sequence[str] | None = None,
    *,
    stop: threading.Event | None = None,
    restore_signal_handlers: bool = True,
) -> int:
    """Run the server until SIGTERM, SIGINT or SIGHUP (or ``stop``, for tests and
    embedding) arrives, then drain and return 0.

    ``restore_signal_handlers``: put the previous handlers back on return (for callers
    that go on running); the ``rndf-server`` command keeps ours to the end, so that a
    second signal during the last steps of a stop cannot kill the process (exit -1)."""
    try:
        config = config_from_args(argv)
    except StartupError as exc:
        print(f"rndf-server: error: {exc}", file=sys.stderr)
        return 2
    undo_logging = setup_logging(config.log_format, config.log_level)
    stop = stop or threading.Event()
    received: list[int] = []
    restore_signals = _install_signal_handlers(received)
    if config.reuse_port:  # a worker of --processes: stop when the supervisor dies
        follow_supervisor()
    try:
        if config.processes > 1:  # a supervisor of worker processes on the shared port
            code = supervise(config, list(sys.argv[1:] if argv is None else argv),
                             lambda: bool(received) or stop.wait(_POLL_S))
            if received:
                logger.info("received %s: the workers drained and stopped", signal.Signals(received[0]).name)
            return code
        with run_server(config):
            while not received and not stop.wait(_POLL_S):
                pass
            if received:
                logger.info("received %s: draining, then stopping", signal.Signals(received[0]).name)
    except StartupError as exc:
        logger.error("cannot start: %s", exc)
        return 1
    finally:
        if restore_signal_handlers:
            restore_signals()
        undo_logging()
    return 0


def run() -> None:
    """The ``rndf-server`` command. Once the server has stopped, further stop signals are
    ignored: Python's finalisation resets handlers it installed to the default (which
    would let a second SIGTERM or SIGHUP kill the exiting process), but not ignored ones."""
    code = main(restore_signal_handlers=False)
    if threading.current_thread() is threading.main_thread():
        for sig in _STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
    sys.exit(code)


if __name__ == "__main__":
    run()
