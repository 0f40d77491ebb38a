"""The console scripts that need an extra: each checks that its extra is installed first.

One distribution, ``rndf``, installs every console script; the base install is the client
alone (numpy, grpcio, protobuf). ``rndf-server``, ``rndf-train`` and ``rndf-bench`` need torch
and the rest of their extra, so without it they say which extra to install and exit 2
instead of failing with a ``ModuleNotFoundError``. This module imports nothing beyond the
standard library, so that it loads in a client-only install.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

__all__ = ["COMMANDS", "Command", "bench", "missing_modules", "server", "train"]

EXIT_MISSING_EXTRA = 2

# The import names of each extra's dependencies (pyproject.toml's optional-dependencies).
_CORE = ("torch", "pytorch_kinematics", "trimesh", "safetensors")
_SERVER = (*_CORE, "grpc_health", "grpc_reflection", "prometheus_client")
_TRAIN = (*_CORE, "igl", "scipy", "tqdm", "matplotlib", "skimage")


@dataclass(frozen=True)
class Command:
    """A console script: its name, the extra it needs, that extra's modules and its target."""

    name: str
    extra: str
    modules: tuple[str, ...]
    target: str  # "package.module:function"


COMMANDS = {
    "rndf-server": Command("rndf-server", "server", _SERVER, "rndf_server.main:run"),
    "rndf-train": Command("rndf-train", "train", _TRAIN, "rndf_training.cli:main"),
    # python-fcl and coal are left out: rndf-bench skips the exact methods without them
    "rndf-bench": Command("rndf-bench", "bench", _TRAIN, "rndf_training.bench:main"),
}


def missing_modules(modules: Sequence[str]) -> list[str]:
    """The names in ``modules`` that cannot be imported here (looked up, not imported)."""
    missing = []
    for name in modules:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            missing.append(name)
    return missing


def missing_extra_message(command: Command, missing: Sequence[str]) -> str:
    return (
        f"{command.name} needs the {command.extra} extra, which is not installed here "
        f"(missing: {', '.join(missing)}). Install it with: pip install 'rndf[{command.extra}]' "
        f"(from a clone: pip install '.[{command.extra}]', or scripts/setup.sh for a venv with "
        "everything). The client (rndf-query, rndf-loadtest, rndf_client) needs no extra."
    )


def launch(name: str) -> int:
    """Run console script ``name``, or say which extra it needs and return 2."""
    command = COMMANDS[name]
    missing = missing_modules(command.modules)
    if missing:
        print(missing_extra_message(command, missing), file=sys.stderr)
        return EXIT_MISSING_EXTRA
    module_name, function_name = command.target.split(":")
    function: Callable[[], int | None] = getattr(importlib.import_module(module_name), function_name)
    return function() or 0


def server() -> int:
    """``rndf-server``."""
    return launch("rndf-server")


def train() -> int:
    """``rndf-train``."""
    return launch("rndf-train")


def bench() -> int:
    """``rndf-bench``."""
    return launch("rndf-bench")
