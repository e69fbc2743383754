"""Distributions of a scene key's value, in user units: the priors of `jaxflow posterior`
(and a scene's [priors] section) and the `--vary` laws of `jaxflow ensemble`
(docs/calibration.md lists them)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class Distribution:
    """`uniform` (flat in p), `loguniform` (flat in ln p), `normal(mean, sd)`,
    `lognormal(median, sd_ln)` (ln p normal with mean ln(median) and sd `sd_ln`),
    `triangular(low, mode, high)`. As a prior it is truncated to the key's bounds, and
    `uniform(a, b)` / `loguniform(a, b)` set those bounds; an ensemble draws from it."""

    kind: str
    args: tuple[float, ...] = ()

    def log_density(self, p):
        """log density at p up to a constant."""
        if self.kind == "uniform":
            return jnp.zeros_like(p)
        if self.kind == "loguniform":
            return -jnp.log(p)
        if self.kind == "normal":
            mean, sd = self.args
            return -0.5 * ((p - mean) / sd) ** 2
        if self.kind == "triangular":
            lo, mode, hi = self.args
            rising = (p - lo) / max(mode - lo, 1e-300)
            falling = (hi - p) / max(hi - mode, 1e-300)
            return jnp.log(jnp.clip(jnp.where(p < mode, rising, falling), 1e-300, None))
        median, sd_ln = self.args
        return -jnp.log(p) - 0.5 * ((jnp.log(p) - math.log(median)) / sd_ln) ** 2

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n independent draws (uniform and loguniform need their bounds as arguments)."""
        if self.kind in ("uniform", "loguniform") and not self.args:
            raise ValueError(f"{self}: give its bounds, e.g. {self.kind}(1, 2)")
        if self.kind == "uniform":
            return rng.uniform(*self.args, size=n)
        if self.kind == "loguniform":
            return np.exp(rng.uniform(*np.log(self.args), size=n))
        if self.kind == "normal":
            return rng.normal(*self.args, size=n)
        if self.kind == "triangular":
            return rng.triangular(*self.args, size=n)
        return np.exp(rng.normal(math.log(self.args[0]), self.args[1], size=n))

    @property
    def bounds(self) -> tuple[float, float] | None:
        return self.args if self.kind in ("uniform", "loguniform") and self.args else None

    def __str__(self):
        return self.kind + (f"({', '.join(f'{a:g}' for a in self.args)})" if self.args else "")


_ARITY = {"uniform": (0, 2), "loguniform": (0, 2), "normal": (2,), "lognormal": (2,),
          "triangular": (3,)}


def parse_distribution(key: str, text: str, flag: str = "--prior") -> Distribution:
    """'normal(20, 2)' -> Distribution; a bad text raises ValueError naming `flag` and
    `key`."""
    where = f"{flag} {key}={text}"
    m = re.fullmatch(r"\s*([a-z]+)\s*(?:\((.*)\))?\s*", text)
    kind = m.group(1) if m else None
    if kind not in _ARITY:
        raise ValueError(f"{where}: expected one of uniform, loguniform, uniform(a,b), "
                         "loguniform(a,b), normal(mean,sd), lognormal(median,sd_ln), "
                         "triangular(low,mode,high)")
    try:
        args = tuple(float(a) for a in m.group(2).split(",")) if m.group(2) else ()
    except ValueError:
        raise ValueError(f"{where}: the arguments must be numbers") from None
    if len(args) not in _ARITY[kind]:
        raise ValueError(f"{where}: {kind} takes "
                         f"{' or '.join(map(str, _ARITY[kind]))} arguments, got {len(args)}")
    if not all(math.isfinite(a) for a in args):
        raise ValueError(f"{where}: the arguments must be finite")
    if kind in ("normal", "lognormal") and args[1] <= 0:
        raise ValueError(f"{where}: the sd must be > 0")
    if kind == "lognormal" and args[0] <= 0:
        raise ValueError(f"{where}: the median must be > 0")
    if args and kind in ("uniform", "loguniform") and not args[0] < args[1]:
        raise ValueError(f"{where}: the lower bound must be below the upper")
    if kind == "loguniform" and args and args[0] <= 0:
        raise ValueError(f"{where}: loguniform needs bounds > 0")
    if kind == "triangular" and not args[0] <= args[1] <= args[2] or (
            kind == "triangular" and not args[0] < args[2]):
        raise ValueError(f"{where}: triangular needs low <= mode <= high, low < high")
    return Distribution(kind, args)


def parse_assignments(items, flag: str, keys=None) -> dict[str, Distribution]:
    """`KEY=DIST` strings (the CLI's --prior, --vary) -> {key: Distribution}; with `keys`,
    every key must be one of them."""
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"{flag} {item}: expected KEY=DIST, e.g. "
                             "basal.friction_deg=normal(20,3)")
        if keys is not None and key not in keys:
            raise ValueError(f"{flag} {key}: not a free key (free: {', '.join(keys)})")
        if key in out:
            raise ValueError(f"{flag} {key}: given twice")
        out[key] = parse_distribution(key, text, flag)
    return out
