"""Shared fixtures: robot descriptions are loaded once per test session.

Imports of the model core are inside the fixtures, so client-only tests run
without torch.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def iiwa():
    from rndf.robot import RobotDescription

    return RobotDescription.load("iiwa")


@pytest.fixture(scope="session")
def allegro():
    from rndf.robot import RobotDescription

    return RobotDescription.load("allegro")
