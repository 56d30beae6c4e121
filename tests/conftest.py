"""Shared fixtures. Shapes are kept small: JAX compile time dominates the suite."""

import os
import shutil
import tempfile

import numpy as np
import pytest

# XLA's CPU backend compiles without LLVM's optimisation passes and with its older
# elemental kernel emitter in the suite (and in the CLI subprocesses it starts, which
# inherit the environment): the tests' shapes are tiny, so compiling costs far more than
# running. The passes were about a quarter of the suite's time; the older emitter compiles
# the labeling walk's kernels in about 0.7x the time of the newer one (at full
# optimisation it runs them slower, so dlojax's own compiles keep the default). Set before
# JAX's backend starts; a user's own XLA_FLAGS are kept.
_TEST_FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}
for _flag, _value in _TEST_FLAGS.items():
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_flag}={_value}".strip()

# Two CPU devices in every test process and the CLI's subprocesses, whatever the
# machine's cores: the batches take the sharded path (dlojax.sharding) as the command
# line's do; tests of the one-device path ask for it.
os.environ.setdefault("JAX_NUM_CPU_DEVICES", "2")

# One compilation cache for the run: the two test processes and the CLI subprocesses
# compile many of the same small computations, and each compile is work a cache read
# saves. Made by the process that starts the others (they inherit the environment) and
# removed when it ends; a cache the user set up is used as it is.
_OWN_CACHE = None
if "PYTEST_XDIST_WORKER" not in os.environ and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = tempfile.mkdtemp(prefix="dlojax-tests-jit-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture
def rng():
    return np.random.default_rng(0)
