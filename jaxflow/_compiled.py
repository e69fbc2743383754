"""One compiled program per call signature for the public kernel functions.

Called outside a trace, a JAX function runs op by op, each op a small program of its own:
the rolling rate's first eager call compiled ~10 s of such programs (measured on the 2-core
development machine), where the same function as one program compiles in ~1 s. `compiled`
wraps a function in `equinox.filter_jit` and turns its positional numbers into arrays
first, so that a new value (a Python float) does not compile a new program; keyword
arguments are options and stay as given (static where they are not arrays)."""

from __future__ import annotations

import functools
import numbers

import equinox as eqx
import jax.numpy as jnp
import numpy as np


def _as_array(a):
    if isinstance(a, (numbers.Number, np.ndarray, np.generic)) and not isinstance(a, bool):
        return jnp.asarray(a)
    return a


def compiled(fn):
    program = eqx.filter_jit(fn)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        return program(*map(_as_array, args), **kwargs)

    return call
