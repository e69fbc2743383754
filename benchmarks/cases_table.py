"""The measured table of cases/README.md: every shipped case with the thesis's parameters
on its reconstructed profile, against the observations and the thesis's own results.

    python benchmarks/cases_table.py > /tmp/table.md
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from jaxflow import outputs
from jaxflow import scene as sc
from jaxflow._runout import simulate_chunked

ROOT = Path(__file__).parent.parent / "cases"


def fmt(v, unit=""):
    if v is None:
        return "—"
    if abs(v) >= 1e5:
        return f"{v:.3g}{unit}"
    return f"{v:.4g}{unit}"


def main():
    rows = ["| case | quantity | simulated | observed ± sd | thesis |", "|---|---|---|---|---|"]
    times = []
    for path in sorted(ROOT.glob("*.toml")):
        s = sc.load(path)
        p = s.path()
        t0 = time.perf_counter()
        r = simulate_chunked(p, s.initial_state(p), s.params(), s.config(), n_chunks=10)
        wall = time.perf_counter() - t0
        summ = outputs.summary(s, r, wall)
        times.append((path.stem, wall, summ["stopped"], summ["mass_balance_error"],
                      summ["max_stiffness"]))
        thesis = s.data["thesis_results"]
        obs = summ["observations"]
        for key in ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
                    "max_erosion_depth_m", "max_entrainment_rate_mps"):
            o = obs.get(key)
            rows.append(f"| {path.stem} | {key} | {fmt(summ[key])} | "
                        f"{fmt(o['observed']) + ' ± ' + fmt(o['sd']) if o else '—'} | "
                        f"{fmt(thesis.get(key))} |")
        for key, o in obs.items():
            if "@" in key:
                rows.append(f"| {path.stem} | {key} | {fmt(o['simulated'])} | "
                            f"{fmt(o['observed'])} ± {fmt(o['sd'])} | — |")
    print("\n".join(rows))
    print()
    print("| case | wall time (s, incl. compile) | stopped | mass balance | max_stiffness |")
    print("|---|---|---|---|---|")
    for name, wall, stopped, mb, stiff in times:
        print(f"| {name} | {wall:.1f} | {stopped} | {mb:.1e} | {stiff:.2f} |")
    print(f"\n(machine: {jax.devices()[0].platform}, jax {jax.__version__}, "
          f"{time.strftime('%Y-%m-%d')})", file=sys.stdout)


if __name__ == "__main__":
    main()
