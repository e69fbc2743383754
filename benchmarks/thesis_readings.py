"""Each case in jaxflow's reading and in the thesis's, and what each single reading moves
(cases/README.md, "The thesis's readings"). No tuning: the scenes as shipped, with only the
reading options changed.

    python benchmarks/thesis_readings.py > /tmp/readings.md

Readings (docs/model.md): the grain radius R (each scene ships its chapter's rule; the
single-option row flips it), `effects.erosion_at_rest`, `effects.flow_depth = "horizontal"`
and `effects.entrained_momentum = "energy"`. "thesis" sets all three effects as the thesis
reads (R as shipped). The cases' geometry by the thesis's rules is not part of it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
from jaxflow import report
from jaxflow import scene as sc
from jaxflow._runout import simulate_chunked

ROOT = Path(__file__).parent.parent / "cases"
QUANTITIES = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
              "max_erosion_depth_m")
THESIS = ["effects.erosion_at_rest=true", "effects.flow_depth='horizontal'",
          "effects.entrained_momentum='energy'"]


def readings(scene):
    flip = "d50" if scene.data["entrainment"]["grain_radius"] == "half_d50" else "half_d50"
    return {"as shipped": [], "thesis": THESIS,
            f"R {flip}": [f"entrainment.grain_radius='{flip}'"],
            "erosion at rest": THESIS[:1], "horizontal depth": THESIS[1:2],
            "energy inclusion": THESIS[2:]}


def run(scene):
    p = scene.path()
    r = simulate_chunked(p, scene.initial_state(p), scene.params(), scene.config(), n_chunks=4)
    return report.summary(scene, r)


def fmt(v):
    return "—" if v is None else f"{v:.3g}" if abs(v) >= 1e4 else f"{v:.4g}"


def main():
    head = "| case | reading | " + " | ".join(QUANTITIES) + " | stopped |"
    rows = [head, "|" + "---|" * (len(QUANTITIES) + 3)]
    t0 = time.perf_counter()
    for path in sorted(ROOT.glob("*.toml")):
        base = sc.load(path)
        if base.law() is None:
            continue
        for name, overrides in readings(base).items():
            s = run(base.with_overrides(overrides) if overrides else base)
            rows.append(f"| {path.stem} | {name} | " + " | ".join(fmt(s[q]) for q in QUANTITIES)
                        + f" | {s['stopped']} |")
        obs = {q: base.data["observations"][q] for q in QUANTITIES
               if q in base.data["observations"] and base.data["observations"][q]}
        thesis = base.data["thesis_results"]
        rows.append(f"| {path.stem} | *observed* | " + " | ".join(
            fmt(obs[q]["value"]) if q in obs else "—" for q in QUANTITIES) + " | |")
        rows.append(f"| {path.stem} | *thesis's result* | " + " | ".join(
            fmt(thesis.get(q)) for q in QUANTITIES) + " | |")
    print("\n".join(rows))
    print(f"\n({time.perf_counter() - t0:.0f} s; {jax.devices()[0].platform}, jax "
          f"{jax.__version__}, {time.strftime('%Y-%m-%d')})", file=sys.stdout)


if __name__ == "__main__":
    main()
