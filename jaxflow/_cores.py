"""The cores this process may run on, which size the CLI's figure workers and an
ensemble's threads. Imports nothing but `os`: the CLI asks before JAX is imported."""

from __future__ import annotations

import os


def available_cores() -> int:
    """A container's or `taskset`'s cores where the OS tells them, else the machine's."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
