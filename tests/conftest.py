"""Tests run in float64 (CONVENTIONS: diffrax and jax-md do the same), with one persistent
compilation cache for the session: a program compiled once (by any test, by either worker
process, or by a notebook's kernel, which inherits the environment) is loaded, not compiled
again, wherever the same program recurs. A fresh folder per session, made by the process
that starts the session (pytest-xdist's workers inherit it through the environment) and
removed by it at the end: nothing from another run is reused."""

import os
import shutil
import subprocess
import sys
import tempfile

from jaxflow._xla_flags import QUICK_COMPILE, as_xla_flags  # (imports no JAX)

# XLA's CPU backend compiles the suite's programs more cheaply: at optimisation level 1
# rather than its default 2, and with its older elemental emitters rather than the fusion
# emitters, the options of the CLI's quick compilation. Most of the suite's time is
# compilation; the programs compute the same (rounding differs in the last bits) and, on
# these small grids, run as fast (docs/benchmarks.md, "The test suite's cost"). For the
# tests and the processes they start (notebook kernels and CLI subprocesses inherit the
# environment). Flags the caller set are kept; and since XLA aborts on a flag it does not
# know, they are set only where a probe process starts with them (a later jaxlib may drop
# one).
_CHEAP = as_xla_flags(QUICK_COMPILE)
# the process that starts the session (pytest-xdist's workers inherit its environment)
_OWNER = "JAXFLOW_TEST_CACHE" not in os.environ


def _xla_starts_with(flags: str) -> bool:
    code = "import jax; jax.numpy.zeros(1).block_until_ready()"
    try:
        probe = subprocess.run([sys.executable, "-c", code], capture_output=True,
                               env={**os.environ, "XLA_FLAGS": flags}, timeout=300)
    except subprocess.TimeoutExpired:
        return False
    return probe.returncode == 0


_given = os.environ.get("XLA_FLAGS", "")
_wanted = " ".join(f"--{k}={v}" for k, v in _CHEAP.items() if k not in _given)
if _wanted and _OWNER:
    _flags = f"{_given} {_wanted}".strip()
    if _xla_starts_with(_flags):
        os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads them when it starts)

jax.config.update("jax_enable_x64", True)
# Implicit rank promotion ((n, 1) + (4,)) is an error, as diffrax's test suite has
# it; the environment variable carries it into the notebooks' kernels and subprocesses.
os.environ["JAX_NUMPY_RANK_PROMOTION"] = "raise"
jax.config.update("jax_numpy_rank_promotion", "raise")

if _OWNER:
    os.environ["JAXFLOW_TEST_CACHE"] = tempfile.mkdtemp(prefix="jaxflow-test-cache-")
_CACHE = os.environ["JAXFLOW_TEST_CACHE"]
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
os.environ["JAXFLOW_CACHE_DIR"] = _CACHE  # the CLI's, when a test runs it in-process
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def pytest_unconfigure(config):
    if _OWNER:
        shutil.rmtree(_CACHE, ignore_errors=True)
