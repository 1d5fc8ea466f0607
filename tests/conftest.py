"""Shared runs: the paper's experiments are run once per test session."""

from __future__ import annotations

import pytest

from twin.scenario import load_scenario
from twin.sim import Simulation


@pytest.fixture(scope="session")
def hypotrochoid():
    return Simulation(load_scenario("hypotrochoid")).run()


@pytest.fixture(scope="session")
def lissajous():
    return Simulation(load_scenario("lissajous")).run()
