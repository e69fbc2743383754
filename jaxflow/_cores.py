"""The cores this process may run on, which size the CLI's figure workers and the threads
that run many compiled calls side by side. Imports nothing heavy: the CLI asks before JAX
is imported."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor


def available_cores() -> int:
    """A container's or `taskset`'s cores where the OS tells them, else the machine's."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def map_on_cores(fn: Callable, items: Iterable, threads: int | None = None) -> Iterator:
    """`fn(x)` for each of `items`, in order, on `threads` threads (default
    `available_cores`): a compiled JAX call releases Python's lock, and XLA runs the calls
    side by side, each on about one core. One thread, or one item, runs them in this one."""
    items = list(items)
    threads = available_cores() if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if threads == 1 or len(items) < 2:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(min(threads, len(items))) as pool:
        yield from pool.map(fn, items)
