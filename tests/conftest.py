"""Shared fixtures: robot descriptions are loaded once per test session."""

from __future__ import annotations

import pytest

from rndf.robot import RobotDescription


@pytest.fixture(scope="session")
def iiwa() -> RobotDescription:
    return RobotDescription.load("iiwa")


@pytest.fixture(scope="session")
def allegro() -> RobotDescription:
    return RobotDescription.load("allegro")
