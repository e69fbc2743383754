"""Checks at the API boundary: a bad value raises a ValueError naming the argument.

Checks apply to concrete values only; traced values (inside jit / grad) pass through,
since the boundary already checked what they were built from.
"""

from __future__ import annotations

import math

import jax
import numpy as np


def concrete(value) -> np.ndarray | None:
    """`value` as a float array, or None where it is traced (or not numeric)."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None


def _as_array(name: str, value) -> np.ndarray | None:
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, bool) or value is None:
        raise ValueError(f"{name} must be a number, got {value!r}")
    arr = concrete(value)
    if arr is None:
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


def positive(name: str, value) -> None:
    """`value` > 0 and finite."""
    arr = _as_array(name, value)
    if arr is not None and not np.all(arr > 0):
        raise ValueError(f"{name} must be > 0, got {value!r}")


def nonnegative(name: str, value) -> None:
    """`value` >= 0 and finite."""
    arr = _as_array(name, value)
    if arr is not None and not np.all(arr >= 0):
        raise ValueError(f"{name} must be >= 0, got {value!r}")


def finite(name: str, value) -> None:
    """`value` finite."""
    _as_array(name, value)


def in_range(name: str, value, lo: float, hi: float, *, hi_open: bool = False,
             unit: str = "") -> None:
    """lo <= value <= hi (or < hi when `hi_open`)."""
    arr = _as_array(name, value)
    if arr is None:
        return
    ok = np.all(arr >= lo) and (np.all(arr < hi) if hi_open else np.all(arr <= hi))
    if not ok:
        bracket = ")" if hi_open else "]"
        raise ValueError(
            f"{name} must lie in [{lo:g}, {hi:g}{bracket}{(' ' + unit) if unit else ''}, "
            f"got {value!r}"
        )


def increasing(name: str, values) -> None:
    """`values` (1D) strictly increasing, where they are concrete."""
    arr = concrete(values)
    if arr is not None and np.any(np.diff(arr) <= 0):
        i = int(np.argmax(np.diff(arr) <= 0))
        raise ValueError(f"{name} must increase strictly: {name}[{i + 1}] = {arr[i + 1]:g} "
                         f"<= {name}[{i}] = {arr[i]:g}")


def choice(name: str, value, options) -> None:
    """`value` is one of `options`."""
    if value not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}, got {value!r}")


def slope_rad(name: str, value) -> None:
    """A slope in [0, pi/2) rad."""
    in_range(name, value, 0.0, math.pi / 2, hi_open=True, unit="rad")
