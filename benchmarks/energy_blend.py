"""What the energy form's blend time tau costs and buys (`effects.energy_blend_time_s`).

    python benchmarks/energy_blend.py [--taus 0,0.1,0.3,1,3] [--out FILE]

The energy form [5-12] adds (X/m) u / (u^2 + c^2) to the momentum form, c^2 = u_e^2 + tau
|X/m| (jaxflow/_runout.py, item 4). For each tau: the flume's and Tsing Shan's summaries
(how much the physics moves), and on Yigong - the case whose tangent blew up with tau = 0 -
the residual Jacobian d r / d ln p by forward mode against central differences (relative
step 1e-3), its largest entry, and the wall time. Writes benchmarks/results/energy_blend_cpu.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

import calibrate as cal
from jaxflow import outputs
from jaxflow import scene as jscene
from jaxflow._runout import simulate

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _timing import machine

CASES = HERE.parent / "cases"


def summary(name: str, tau: float) -> dict:
    scene = jscene.load(CASES / f"{name}.toml").with_overrides(
        [f"effects.energy_blend_time_s={tau}"])
    t0 = time.perf_counter()
    r = simulate(scene.path(), scene.initial_state(), scene.params(), scene.config())
    s = outputs.summary(scene, r)
    keys = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
            "max_flow_height_m", "max_erosion_depth_m", "duration_s")
    return {k: s[k] for k in keys} | {"wall_s": time.perf_counter() - t0}


def yigong_tangent(tau: float, rel: float = 1e-3) -> dict:
    scene = jscene.load(CASES / "yigong_2000.toml").with_overrides(
        [f"effects.energy_blend_time_s={tau}"])
    problem = cal.Problem(scene)
    p = jnp.asarray(problem.p_scene)
    t0 = time.perf_counter()
    jac = np.asarray(jax.jacfwd(problem.residuals_p)(p)) * np.asarray(p)
    t_jac = time.perf_counter() - t0
    f = jax.jit(problem.residuals_p)
    fd = np.stack([(np.asarray(f(p.at[i].mul(1 + rel))) - np.asarray(f(p.at[i].mul(1 - rel))))
                   / (2 * rel) for i in range(len(p))], axis=1)
    finite = bool(np.all(np.isfinite(jac)))
    return {"observations": [o.label for o in problem.obs], "jacobian_dr_dlnp": jac.tolist(),
            "finite_difference": fd.tolist(), "max_abs_entry": float(np.max(np.abs(jac))),
            "ad_minus_fd_max": float(np.max(np.abs(jac - fd))) if finite else None,
            "jacobian_wall_s": t_jac}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--taus", default="0,0.1,0.3,1,3")
    ap.add_argument("--out", default=str(HERE / "results" / "energy_blend_cpu.json"))
    a = ap.parse_args()
    rows = []
    for tau in [float(t) for t in a.taus.split(",")]:
        row = {"tau_s": tau, "usgs_flume_2009": summary("usgs_flume_2009", tau),
               "tsing_shan_1990": summary("tsing_shan_1990", tau),
               "yigong_2000": summary("yigong_2000", tau) | yigong_tangent(tau)}
        rows.append(row)
        fl, ts, yg = row["usgs_flume_2009"], row["tsing_shan_1990"], row["yigong_2000"]
        print(f"tau {tau:g} s | flume runout {fl['runout_distance_m']:.2f} m, peak height "
              f"{fl['max_flow_height_m']:.3f} m | Tsing Shan runout {ts['runout_distance_m']:.1f} m,"
              f" volume {ts['final_volume_m3']:.0f} | Yigong runout {yg['runout_distance_m']:.0f},"
              f" volume {yg['final_volume_m3']:.4g}, max |J| {yg['max_abs_entry']:.3g}, "
              f"|AD - FD| {yg['ad_minus_fd_max']}", flush=True)
        Path(a.out).write_text(json.dumps({"machine": machine(), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
