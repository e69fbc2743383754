"""The same hard and benchmark cases in the current precision, as one JSON object.

    JAX_ENABLE_X64=1 python benchmarks/precision.py     # float64
    JAX_ENABLE_X64=0 python benchmarks/precision.py     # float32
    ... precision.py --quick                            # what the test compares

The full run adds every shipped case's outputs and their forward-mode elasticities in
phi_b (the calibration's tangents).

`tests/test_hard_cases.py` runs `main` in its float64 process and this script in float32,
and compares them; the README of the catalogue
(`docs/hard_cases.md`) says where float32 breaks.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxflow as jf
import jaxflow.verification as jfv
from jaxflow import scene as jscene

DEG = math.pi / 180
CASES = Path(__file__).resolve().parent.parent / "cases"
# the shipped cases (tsing_shan_sensitivity is Tsing Shan's Table 5-1 twin)
SHIPPED = sorted(p.stem for p in CASES.glob("*.toml") if p.stem != "tsing_shan_sensitivity")


def _finite(x):
    return bool(jnp.all(jnp.isfinite(jnp.asarray(x))))


def case_elasticities(case: str) -> dict:
    """A shipped case as the scene sets it: d ln y / d ln phi_b of runout, final volume and
    max front speed by forward mode (one tangent, the compiled run), and whether it is
    finite."""
    s = jscene.load(CASES / f"{case}.toml")
    path, s0, params, cfg = s.path(), s.initial_state(), s.params(), s.config()

    def outputs(phi):
        r = jf.simulate(path, s0, eqx.tree_at(lambda q: q.basal_friction_rad, params, phi), cfg)
        return jnp.stack([r.runout_distance_m, r.final_volume_m3, r.max_front_velocity_mps])

    phi = params.basal_friction_rad
    y, dy = jax.jit(lambda q: jax.jvp(outputs, (q,), (jnp.ones_like(q),)))(phi)
    el = np.asarray(dy) * float(phi) / np.asarray(y)
    return {"outputs": [float(v) for v in np.asarray(y)],
            "elasticities_phi_b": [float(v) for v in el], "finite": bool(np.all(np.isfinite(el)))}


def main(full: bool = True) -> dict:
    """`full=False` (the test's, `--quick` here) leaves out what the test does not compare:
    the ODE path of the rate and B6."""
    out = {"x64": bool(jax.config.jax_enable_x64)}
    flume = jf.Bed.from_units(d50_mm=4, particle_density_kgm3=2700, alpha0_mean_deg=25,
                              alpha0_sd_rad=0.1)
    tau = 5040 * math.tan(39 * DEG)
    out["flume_rate_quadrature"] = float(jf.rolling_rate_from_stress(flume, tau, 31 * DEG))
    if full:
        out["flume_rate_ode"] = float(jf.rolling_rate_from_stress(
            flume, tau, 31 * DEG, method="ode", rtol=1e-6, atol=1e-8))
    g = jax.jit(jax.grad(lambda m: jf.rolling_rate_from_stress(
        jf.Bed(flume.grain, jf.Alpha0Distribution(m, flume.alpha0.sd_rad)), tau, 31 * DEG)))
    out["flume_rate_dmean"] = float(g(flume.alpha0.mean_rad))
    t_r = float(jf.rolling_threshold(flume.grain, 31 * DEG, 10 * DEG))
    out["time_just_above_threshold"] = float(jf.rolling_time(flume.grain, t_r * (1 + 1e-5),
                                                             31 * DEG, 10 * DEG))
    for d50 in (0.1, 3000.0):
        b = jf.Bed.from_units(d50_mm=d50, particle_density_kgm3=2700, alpha0_mean_deg=25,
                              alpha0_sd_rad=0.1)
        out[f"rate_d50_{d50:g}mm_4kPa"] = float(jf.rolling_rate_from_stress(b, 4081.0, 0.5))
    out["B1"] = jfv.b1_energy_line()
    out["B2_slope"] = jfv.b2_voellmy_slope()
    if full:
        out["B6"] = jfv.b6_mass_gain()
    bed = jf.Bed.from_units(d50_mm=50, particle_density_kgm3=2600, alpha0_mean_deg=23,
                            alpha0_sd_rad=0.1)
    path = jf.FlowPath.from_profile([0, 200, 215, 1500], [300, 130, 0, 0], cell_size_m=2.0,
                                erodible_zones=[(0, 1500, 2.0)], width_m=10.0)
    s0 = jf.uniform_source(path, 10.0, 60.0, 2000.0, 10)
    p = jf.RunoutParams.from_units(basal_friction_deg=25, turbulence_ms2=300,
                                   internal_friction_deg=35, unit_weight_knm3=20,
                                   bulking_ratio=1.2, law=jf.RollingLaw(bed))
    r = jf.simulate(path, s0, p, jf.RunoutConfig(t_end_s=150.0, n_saves=300))
    out["cliff_run"] = {"runout_m": float(r.runout_distance_m),
                        "final_volume_m3": float(r.final_volume_m3),
                        "max_front_velocity_mps": float(r.max_front_velocity_mps),
                        "stopped": bool(r.stopped),
                        "mass_balance_error": float(r.mass_balance_error(1.2)),
                        "finite": _finite(r.x) and _finite(r.u) and _finite(r.volume)}
    if full:  # runout, final volume, max front speed of each case and their slopes in phi_b
        out["cases"] = {case: case_elasticities(case) for case in SHIPPED}
    return out


if __name__ == "__main__":
    print(json.dumps(main(full="--quick" not in sys.argv[1:])))
