"""The models shipped inside the installed ``rndf`` package (``rndf/models/``).

Here, not in the server, so that training and the benchmark find them without importing
the serving layer.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

__all__ = ["bundled_model_dir"]


def bundled_model_dir() -> Path:
    """The models shipped inside the installed ``rndf`` package (``rndf/models/``)."""
    return Path(str(importlib.resources.files("rndf") / "models"))
