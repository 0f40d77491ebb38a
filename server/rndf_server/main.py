"""``rndf-server``: serve until SIGTERM or SIGINT, then drain and exit 0.

    rndf-server --model-dir models/ --address 0.0.0.0:50051 --metrics-port 9464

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

__all__ = ["main"]

logger = logging.getLogger(__name__)


def _install_signal_handlers(stop: threading.Event) -> Callable[[], None]:
    """SIGTERM and SIGINT set ``stop``; returns a function restoring the old handlers.
    Signals can only be handled on the main thread; elsewhere nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handle(signum: int, _frame: object) -> None:
        logger.info("received %s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, handle) for sig in (signal.SIGTERM, signal.SIGINT)}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore


def main(argv: Sequence[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """Run the server until a signal (or ``stop``, for tests and embedding) arrives."""
    try:
        config = config_from_args(argv)
    except StartupError as exc:
        print(f"rndf-server: error: {exc}", file=sys.stderr)
        return 2
    undo_logging = setup_logging(config.log_format, config.log_level)
    stop = stop or threading.Event()
    restore_signals = _install_signal_handlers(stop)
    try:
        with run_server(config):
            while not stop.wait(0.5):  # a timed wait, so that signal handlers run promptly
                pass
    except StartupError as exc:
        logger.error("cannot start: %s", exc)
        return 1
    finally:
        restore_signals()
        undo_logging()
    return 0


if __name__ == "__main__":
    sys.exit(main())
