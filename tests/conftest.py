"""Shared fixtures. Shapes are kept small: JAX compile time dominates the suite."""

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(0)
