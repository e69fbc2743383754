"""The analytical benchmarks' errors at default settings (B1-B4, B6; jaxflow.verification),
plus the warm time of a Tsing Shan-sized stand-in and of its gradient. The work-precision
figures (error against time for every knob, the NumPy and scipy baselines, ensembles) live
in benchmarks/bench.py (`jaxflow bench`); this script is the analytic-error report.

    python benchmarks/runout.py [--json]

The Tsing Shan-sized profile below is a coarse stand-in (45 deg upper slopes, 37 -> 20 deg
lower slopes, 10 deg footslopes, a 3 m erodible layer, 10 m wide channel, 355 m^3 source)
for timing only; the reconstructed case lives in cases/.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, time_call

import jaxflow as jf
import jaxflow.verification as jfv


def tsing_shan_sized(erodible_from_m: float = 100.0):
    """The stand-in path (a 3 m layer from `erodible_from_m` to 700 m) and its 30-slice
    355 m^3 source; also the NumPy baseline's case in bench.py."""
    xs, zs = [0.0], [500.0]
    for dx, deg in ((100, 45), (100, 37), (100, 31), (100, 26), (100, 20), (500, 10), (300, 2)):
        xs.append(xs[-1] + dx)
        zs.append(zs[-1] - dx * math.tan(math.radians(deg)))
    path = jf.FlowPath.from_profile(xs, zs, cell_size_m=2.0, erodible_zones=[(erodible_from_m, 700, 3.0)],
                                width_m=10.0)
    return path, jf.uniform_source(path, 20.0, 60.0, 355.0, 30)


def main() -> dict:
    out = {"machine": machine()}
    out["analytic_errors_at_defaults"] = {
        "B1": jfv.b1_energy_line(), "B2_slope": jfv.b2_voellmy_slope(),
        "B2_flat": jfv.b2_voellmy_flat(), "B3_200_slices": jfv.b3_dam_break(200),
        "B4_200_slices": jfv.b4_parabolic_cap(200), "B6": jfv.b6_mass_gain()}
    path, s0 = tsing_shan_sized()
    bed = jf.Bed.from_units(d50_mm=50, particle_density_kgm3=2600, alpha0_mean_deg=23,
                            alpha0_sd_rad=0.1)
    cfg = jf.RunoutConfig(t_end_s=200.0, n_saves=400)

    def params(phi, xi, mean, entrain=True):
        law = jf.RollingLaw(eqx.tree_at(lambda b: b.alpha0.mean_rad, bed, mean)) if entrain else None
        return jf.RunoutParams(phi, xi, jnp.asarray(math.radians(35)), jnp.asarray(20e3 / 9.81),
                               jnp.asarray(1.2), law)

    theta = jnp.array([math.radians(30), 300.0, math.radians(23)])
    for entrain in (False, True):
        f = jax.jit(lambda th, e=entrain: jf.simulate(path, s0, params(*th, e), cfg))
        key = "forward_with_entrainment" if entrain else "forward_without_entrainment"
        out[key] = time_call(lambda th, f=f: f(th).final.x, theta, repeats=3)
        r = f(theta)
        out[key].update(runout_m=float(r.runout_distance_m), final_volume_m3=float(r.final_volume_m3),
                        max_front_velocity_mps=float(r.max_front_velocity_mps),
                        stopped=bool(r.stopped), steps=int(r.steps_taken), dt_min_s=float(r.final.min_dt))
    out["entrainment_cost_ratio"] = (out["forward_with_entrainment"]["warm_min_s"]
                                     / out["forward_without_entrainment"]["warm_min_s"])

    def runout(th):
        return jf.simulate(path, s0, params(*th), cfg).runout_distance_m

    fwd = jax.jit(jax.jacfwd(runout))
    rev = jax.jit(jax.grad(runout))
    out["gradient_forward_mode"] = time_call(fwd, theta, repeats=2)
    out["gradient_reverse_mode"] = time_call(rev, theta, repeats=2)
    g_f, g_r = fwd(theta), rev(theta)
    out["gradient"] = {"d_runout/d_basal_friction_rad": float(g_f[0]),
                       "d_runout/d_xi": float(g_f[1]), "d_runout/d_alpha0_mean_rad": float(g_f[2]),
                       "forward_vs_reverse_max_rel_diff": float(jnp.max(jnp.abs(g_f - g_r)
                                                                        / jnp.abs(g_r)))}
    base = out["forward_with_entrainment"]["warm_min_s"]
    out["gradient_over_forward"] = {"forward_mode": out["gradient_forward_mode"]["warm_min_s"] / base,
                                    "reverse_mode": out["gradient_reverse_mode"]["warm_min_s"] / base}
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--json", action="store_true")
    res = main()
    print(json.dumps(res, indent=None if p.parse_args().json else 2, default=str))
