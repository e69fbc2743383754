"""Timing helpers shared by the benchmark scripts (CONVENTIONS: warm time inside one jit,
after a warm-up call, block_until_ready, minimum of repeats; compile time on its own)."""

from __future__ import annotations

import platform
import time

import jax


def time_call(fn, *args, repeats: int = 20) -> dict:
    """Compile+first-call time and the min / median warm time of `fn(*args)` (seconds)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        warm.append(time.perf_counter() - t0)
    warm.sort()
    return {"compile_and_first_s": first, "warm_min_s": warm[0], "warm_median_s": warm[len(warm) // 2]}


def machine() -> dict:
    """Where the figures were measured."""
    dev = jax.devices()[0]
    return {
        "device": f"{dev.platform}:{dev.device_kind}",
        "cpu_count": __import__("os").cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "date": time.strftime("%Y-%m-%d"),
    }
