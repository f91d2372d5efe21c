"""Fixtures of the schema tests."""

import copy

import pytest
from robot_files import PACKAGED


@pytest.fixture
def doc():
    """A fresh copy of the packaged robot file's document."""
    return copy.deepcopy(PACKAGED)
