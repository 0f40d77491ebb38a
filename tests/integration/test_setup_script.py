"""scripts/setup.sh redoes the editable install only when pyproject.toml is newer than its stamp."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _fake_venv(tmp_path: Path) -> tuple[Path, Path]:
    """A venv whose python records pip's invocations (and installs nothing); the rest is the
    project's Python, so that torch and rndf import as in the project venv."""
    venv, log = tmp_path / "venv", tmp_path / "pip.log"
    (venv / "bin").mkdir(parents=True)
    python = venv / "bin" / "python"
    python.write_text(
        "#!/bin/sh\n"
        f'if [ "$1" = "-m" ] && [ "$2" = "pip" ]; then echo "$@" >> "{log}"; exit 0; fi\n'
        f'exec "{sys.executable}" "$@"\n'
    )
    python.chmod(0o755)
    return venv, log


def _setup(venv: Path) -> str:
    env = {**os.environ, "RNDF_VENV": str(venv), "EXTRAS": "server"}
    done = subprocess.run([str(REPO / "scripts" / "setup.sh")], env=env, capture_output=True, text=True,
                          timeout=120, check=True)
    return done.stdout


def _pip_calls(log: Path) -> list[str]:
    return log.read_text().splitlines() if log.exists() else []


@pytest.mark.slow
def test_setup_installs_once_then_only_after_pyproject_changes(tmp_path):
    venv, log = _fake_venv(tmp_path)
    out = _setup(venv)
    import torch

    assert out.splitlines() == ["setup: installing rndf[server]", f"setup: done (torch {torch.__version__})"]
    assert [c for c in _pip_calls(log) if "install" in c] == [
        "-m pip --disable-pip-version-check install -q -e .[server]"
    ]
    stamp = venv / ".rndf-installed-server"
    assert stamp.exists()

    out = _setup(venv)  # nothing changed: no pip at all
    assert "rndf[server] is installed and current" in out and len(_pip_calls(log)) == 1

    old = (REPO / "pyproject.toml").stat().st_mtime - 60
    os.utime(stamp, (old, old))  # as if pyproject.toml had been edited since the install
    out = _setup(venv)
    assert "setup: installing rndf[server]" in out and len(_pip_calls(log)) == 2
    assert stamp.stat().st_mtime > old
