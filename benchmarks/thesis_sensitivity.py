"""The thesis's sensitivity study (§5.5, Table 5-1, Fig. 5-7) rerun: each parameter of the
Tsing Shan base case changed by -20, -10, +10, +20 % one at a time, in jaxflow's reading
and in the thesis's (benchmarks/thesis_readings.py), as percentage changes of the outputs.

    python benchmarks/thesis_sensitivity.py > /tmp/sensitivity.md
"""

from __future__ import annotations

import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

import calibrate as cal
from jaxflow import scene as sc

ROOT = Path(__file__).parent.parent / "cases"
FREE = ("entrainment.alpha0_mean_deg", "material.internal_friction_deg",
        "basal.turbulence_ms2", "basal.friction_deg")
STEPS = (-0.2, -0.1, 0.1, 0.2)
SHOWN = ("max_front_velocity_mps", "runout_distance_m", "final_volume_m3",
         "max_entrainment_rate_mps")
THESIS = ["effects.erosion_at_rest=true", "effects.flow_depth='horizontal'",
          "effects.entrained_momentum='energy'"]


def main():
    base = sc.load(ROOT / "tsing_shan_sensitivity.toml")
    rows = ["| reading | parameter | step | " + " | ".join(SHOWN) + " |",
            "|" + "---|" * (len(SHOWN) + 3)]
    t0 = time.perf_counter()
    for reading, overrides in (("jaxflow", []), ("thesis", THESIS)):
        problem = cal.Problem(base.with_overrides(overrides) if overrides else base, FREE)
        oat = cal.one_at_a_time(problem, problem.p_scene, STEPS)  # % changes
        cols = [cal.OUTPUTS.index(k) for k in SHOWN]
        for i, key in enumerate(FREE):
            for j, step in enumerate(STEPS):
                rows.append(f"| {reading} | {key.split('.')[-1]} | {100 * step:+.0f} % | "
                            + " | ".join(f"{oat[i, j, c]:+.1f} %" for c in cols) + " |")
    print("\n".join(rows))
    print(f"\n({time.perf_counter() - t0:.0f} s; {jax.devices()[0].platform}, jax "
          f"{jax.__version__}, {time.strftime('%Y-%m-%d')})")
    return np.asarray(oat)


if __name__ == "__main__":
    main()
