"""Shared fixtures. Shapes are kept small: JAX compile time dominates the suite."""

import os

import numpy as np
import pytest

# XLA's CPU backend compiles without LLVM's optimisation passes in the suite (and in the
# CLI subprocesses it starts, which inherit the environment): the tests' shapes are tiny,
# so compiling costs far more than running, and the passes were about a quarter of the
# suite's time. Set before JAX's backend starts; a user's own XLA_FLAGS are kept.
_NO_OPT = "--xla_backend_optimization_level=0"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_NO_OPT}".strip()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
