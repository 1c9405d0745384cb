"""Shared fixtures. Importing endostate turns float64 on for every test."""

import endostate  # noqa: F401
import pytest

from endostate.params import load_model


@pytest.fixture(scope="session")
def model():
    return load_model()
