"""Signals: the handler never blocks, and SIGTERM, SIGINT and SIGHUP at random moments,
idle and under load, each drain the server and exit 0 within the grace period."""

from __future__ import annotations

import importlib.util
import io
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "sigterm_stress.py"


def _stress_module():
    spec = importlib.util.spec_from_file_location("sigterm_stress", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_the_handler_returns_while_the_main_thread_holds_a_lock():
    """The signal arrives while the main thread is inside ``stop.wait`` holding the Event's
    lock, or inside a logging call holding a handler's lock: the old handler, which logged
    and called ``stop.set()``, deadlocked there (once in ~130 SIGTERMs)."""
    code = textwrap.dedent(
        """
        import logging, signal, threading
        from rndf_server.main import _install_signal_handlers
        logging.basicConfig()
        received = []
        _install_signal_handlers(received)
        stop = threading.Event()
        handler = logging.getLogger().handlers[0]
        with stop._cond, handler.lock:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                signal.raise_signal(sig)
        print(received)
        """
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str([int(signal.SIGTERM), int(signal.SIGINT), int(signal.SIGHUP)])


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_signals_at_random_moments_drain_and_exit_0(sig):
    """A few runs here (RNDF_SIGNAL_RUNS to change); scripts/sigterm_stress.py runs hundreds."""
    stress = _stress_module()
    runs = int(os.environ.get("RNDF_SIGNAL_RUNS", "4" if sig == signal.SIGTERM else "2"))
    out = io.StringIO()
    outcomes = stress.stress(runs, sig=sig, grace=5.0, seed=int(sig), out=out)
    assert all(o.ok for o in outcomes), out.getvalue()
    assert any(o.loaded and o.calls > 0 for o in outcomes)
