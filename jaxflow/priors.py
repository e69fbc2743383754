"""Prior densities of a back-analysis's free keys, in user units (`jaxflow posterior`, the
scene's [priors] section; calibrate/posterior.py uses them, docs/calibration.md lists them)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import jax.numpy as jnp


@dataclass(frozen=True)
class Prior:
    """A prior density in user units, truncated to the key's bounds: `uniform` (flat in p),
    `loguniform` (flat in ln p), `normal(mean, sd)`, `lognormal(median, sd_ln)` (ln p normal
    with mean ln(median) and sd `sd_ln`). `uniform(a, b)` and `loguniform(a, b)` also set
    the key's bounds."""

    kind: str
    args: tuple[float, ...] = ()

    def log_density(self, p):
        """log prior(p) up to a constant."""
        if self.kind == "uniform":
            return jnp.zeros_like(p)
        if self.kind == "loguniform":
            return -jnp.log(p)
        if self.kind == "normal":
            mean, sd = self.args
            return -0.5 * ((p - mean) / sd) ** 2
        median, sd_ln = self.args
        return -jnp.log(p) - 0.5 * ((jnp.log(p) - math.log(median)) / sd_ln) ** 2

    @property
    def bounds(self) -> tuple[float, float] | None:
        return self.args if self.kind in ("uniform", "loguniform") and self.args else None

    def __str__(self):
        return self.kind + (f"({', '.join(f'{a:g}' for a in self.args)})" if self.args else "")


_ARITY = {"uniform": (0, 2), "loguniform": (0, 2), "normal": (2,), "lognormal": (2,)}


def parse_prior(key: str, text: str) -> Prior:
    """'normal(20, 2)' -> Prior; a bad text raises ValueError naming `key`."""
    m = re.fullmatch(r"\s*([a-z]+)\s*(?:\((.*)\))?\s*", text)
    kind = m.group(1) if m else None
    if kind not in _ARITY:
        raise ValueError(f"--prior {key}={text}: expected one of uniform, loguniform, "
                         "uniform(a,b), loguniform(a,b), normal(mean,sd), "
                         "lognormal(median,sd_ln)")
    try:
        args = tuple(float(a) for a in m.group(2).split(",")) if m.group(2) else ()
    except ValueError:
        raise ValueError(f"--prior {key}={text}: the arguments must be numbers") from None
    if len(args) not in _ARITY[kind]:
        raise ValueError(f"--prior {key}={text}: {kind} takes "
                         f"{' or '.join(map(str, _ARITY[kind]))} arguments, got {len(args)}")
    if not all(math.isfinite(a) for a in args):
        raise ValueError(f"--prior {key}={text}: the arguments must be finite")
    if kind in ("normal", "lognormal") and args[1] <= 0:
        raise ValueError(f"--prior {key}={text}: the sd must be > 0")
    if kind == "lognormal" and args[0] <= 0:
        raise ValueError(f"--prior {key}={text}: the median must be > 0")
    if args and kind in ("uniform", "loguniform") and not args[0] < args[1]:
        raise ValueError(f"--prior {key}={text}: the lower bound must be below the upper")
    if kind == "loguniform" and args and args[0] <= 0:
        raise ValueError(f"--prior {key}={text}: loguniform needs bounds > 0")
    return Prior(kind, args)
