from __future__ import annotations

import numpy as np
import pytest

import dcmotor_env


@pytest.fixture(scope="session")
def trial1() -> dcmotor_env.Scenario:
    return dcmotor_env.Scenario.trial(1)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
