"""Tests run in float64 (CONVENTIONS: diffrax and jax-md do the same)."""

import jax

jax.config.update("jax_enable_x64", True)
