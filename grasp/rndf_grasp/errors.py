"""The planner's one user-facing error: what went wrong and with which item, no traceback."""

from __future__ import annotations

__all__ = ["GraspError", "ModelMissing", "OutOfReach", "SceneError"]


class GraspError(Exception):
    """A failure the command line reports as one line (exit status 2)."""


class SceneError(GraspError):
    """A scene that cannot be used: unknown keys, wrong units, a missing or unreadable mesh.
    The message starts with the item, e.g. ``object.mesh``."""


class OutOfReach(GraspError):
    """The object lies beyond the arm's reach (no initial pose puts the palm at it)."""


class ModelMissing(GraspError):
    """The server does not serve the model the planner needs."""
