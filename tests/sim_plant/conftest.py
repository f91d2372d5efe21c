"""The robot and its CAN configuration (the packaged robot file), shared by the plant's tests."""

from __future__ import annotations

import pytest

from amber_hil.config import can_config as can_config_of
from amber_hil.config import load_robot, load_robot_file


@pytest.fixture(scope="session")
def robot():
    return load_robot()


@pytest.fixture(scope="session")
def can_config(robot):
    return can_config_of(load_robot_file())
