"""Warm time of one jitted rate evaluation for a batch of 30 (tau, theta) pairs, per path.

    python benchmarks/kernel_batch.py [--json]

The batch is what the runout asks for per step (one pair per slice). Flume material
(BENCHMARKS B7); stresses 0.5-8 kPa, slopes 5-40 deg.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, time_call

import jaxflow as jf


def main() -> dict:
    rng = np.random.default_rng(0)
    taus = jnp.asarray(rng.uniform(500, 8000, 30))
    thetas = jnp.deg2rad(jnp.asarray(rng.uniform(5, 40, 30)))
    out = {"machine": machine(), "batch": 30}
    for friction in (None, 0.7):
        bed = jf.Bed.from_units(d50_mm=4, particle_density_kgm3=2700, alpha0_mean_deg=25,
                                alpha0_sd_rad=0.1, contact_friction=friction)
        for method in ("quadrature", "ode"):
            f = jax.jit(lambda t, th, b=bed, m=method: jf.rolling_rate_batch(b, t, th, method=m))
            key = f"{method}{'' if friction is None else '_slip'}"
            out[key] = time_call(f, taus, thetas, repeats=5 if method == "ode" else 50)
            out[key]["rate_mean_mps"] = float(jnp.mean(f(taus, thetas)))
        out[f"ode_over_quadrature{'' if friction is None else '_slip'}"] = (
            out[f"ode{'' if friction is None else '_slip'}"]["warm_min_s"]
            / out[f"quadrature{'' if friction is None else '_slip'}"]["warm_min_s"])
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--json", action="store_true")
    res = main()
    print(json.dumps(res, indent=None if p.parse_args().json else 2))
