"""Timing helpers shared by the benchmark scripts (CONVENTIONS: warm time inside one jit,
after a warm-up call, block_until_ready, minimum of repeats; compile time on its own)."""

from __future__ import annotations

import platform
import time

import jax


def time_call(fn, *args, repeats: int = 20) -> dict:
    """Compile+first-call time and the min / median warm time of `fn(*args)` (seconds)."""
    out = time_alternated({"call": (fn, args)}, rounds=repeats)["call"]
    del out["warm_s"]
    return out


def time_alternated(calls: dict, rounds: int = 7) -> dict:
    """The compile+first-call time and the min / median warm time (seconds) of each of
    `calls` (name -> (fn, args)), with the warm calls alternated: every function once per
    round, so that the machine's drift over the rounds falls on each alike and a ratio of
    two of them is of the same moments. Each also gets `warm_s`, its time in every round,
    in order."""
    out = {}
    for name, (fn, args) in calls.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out[name] = {"compile_and_first_s": time.perf_counter() - t0, "warm_s": []}
    for _ in range(rounds):
        for name, (fn, args) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            out[name]["warm_s"].append(time.perf_counter() - t0)
    for r in out.values():
        warm = sorted(r["warm_s"])
        r["warm_min_s"], r["warm_median_s"] = warm[0], warm[len(warm) // 2]
    return out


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
