"""Tests run in float64 (CONVENTIONS: diffrax and jax-md do the same), with one persistent
compilation cache for the session: a program compiled once (by any test, or by a notebook's
kernel, which inherits the environment) is loaded, not compiled again, wherever the same
program recurs. A fresh folder per session, removed at the end: nothing from another run is
reused."""

import os
import shutil
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)

_CACHE = tempfile.mkdtemp(prefix="jaxflow-test-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
os.environ["JAXFLOW_CACHE_DIR"] = _CACHE  # the CLI's, when a test runs it in-process
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


@pytest.fixture(scope="session", autouse=True)
def _remove_compilation_cache():
    yield
    shutil.rmtree(_CACHE, ignore_errors=True)
