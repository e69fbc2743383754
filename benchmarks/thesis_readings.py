"""Each case in jaxflow's reading and in the thesis's, and what each single reading moves
(cases/README.md, "The thesis's readings"). No tuning: the scenes as shipped, with only the
reading options and, in the geometry rows, the width, source and layers changed.

    python benchmarks/thesis_readings.py > /tmp/readings.md

Readings (docs/model.md): the grain radius R (each scene ships its chapter's rule; the
single-option row flips it), `effects.erosion_at_rest`, `effects.flow_depth = "horizontal"`
and `effects.entrained_momentum = "energy"`. "thesis" sets all three effects as the thesis
reads (R as shipped). "thesis geometry" rebuilds the scene by the thesis's rules
(`thesis_geometry`), "thesis + geometry" does both.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

from jaxflow import outputs
from jaxflow import scene as sc
from jaxflow._path import width_at
from jaxflow._runout import simulate_chunked, slice_geometry

ROOT = Path(__file__).parent.parent / "cases"
QUANTITIES = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
              "max_erosion_depth_m", "max_deposit_thickness_m")
THESIS = ["effects.erosion_at_rest=true", "effects.flow_depth='horizontal'",
          "effects.entrained_momentum='energy'"]


# The cases' geometry by the thesis's rules (the thesis of docs/model.md). The model
# width is constant, W = source volume / the source's area in the 2D profile (§6.5 for
# Yigong: "a uniform width, 173m"; §5.6.4 for Tsing Shan: the path "having constant
# width"; the W_model of [6-7]); the uniform source sheet is as thick as the thesis's
# initial slice heights where the text gives them (the width then follows from the rule);
# erodible layers are at least as deep as the thesis's maximum erosion. Our choices within
# the rule: a uniform sheet (the thesis's sources are not uniform), the thesis's maximum or
# mean height as its thickness.
SOURCE_HEIGHT_M = {
    "niumian_2008": 261.0,  # §7.4.3.3: "Maximum height of the slices is 261 m when the rock
    # avalanche starts to move"
    "fjaerland_2004": 20.0,  # §7.5.3.3: "Mean height of all the slices is about 20 m"
    "zymoetz_2002": 57.0,  # §7.7.3.3: "Maximum height is around 57 m found at t = 0s"
}
EROSION_M = {
    "tsing_shan_1990": 6.07,  # §5.6.3: "Maximum depth of erosion is 6.07m"
    "tsing_shan_sensitivity": 6.07,
    "niumian_2008": 25.0,  # §7.4.3.3: "The maximum depth of erosion is 25 m"
    "fjaerland_2004": 21.0,  # §7.5.3.3: "The maximum depth of erosion is 21 m"
    "yigong_2000": 108.0,  # §6.6.1: "The calculated maximum depth of erosion is 108m"
}


def thesis_geometry(scene) -> tuple[list[str], dict]:
    """The scene's overrides for the thesis's geometry (none where the scene already
    follows the rules), and what they set (the table)."""
    name = scene.data["scene"]["name"]
    path, s0 = scene.path(), scene.initial_state()
    _, length, _, xc = slice_geometry(path, s0.z_bed, s0.x)
    volume = float(np.sum(s0.volume))
    area_2d = float(np.sum(s0.volume / np.asarray(width_at(path, xc))))
    base = float(np.sum(length))  # the source's length along the slope
    height = SOURCE_HEIGHT_M.get(name, area_2d / base)
    w = scene.data["width"]
    width = volume / (height * base) if name in SOURCE_HEIGHT_M or w["widths_m"] else (
        w["width_m"])
    zones = [dict(z, thickness_m=max(z["thickness_m"], EROSION_M.get(name, 0.0)))
             for z in scene.data["entrainment"]["zones"]]
    text = ", ".join("{" + ", ".join(f"{k} = {v!r}" for k, v in z.items()) + "}" for z in zones)
    changed = bool(w["widths_m"]) or width != w["width_m"] or zones != (
        scene.data["entrainment"]["zones"])
    overrides = [f"width.width_m={width!r}", "width.x_m=[]", "width.widths_m=[]",
                 "width.csv=''", f"entrainment.zones=[{text}]"] if changed else []
    return overrides, {"width_m": width, "source_depth_m": height,
                       "shipped_source_depth_m": area_2d / base,
                       "layers_m": [z["thickness_m"] for z in zones]}


def readings(scene):
    flip = "d50" if scene.data["entrainment"]["grain_radius"] == "half_d50" else "half_d50"
    out = {"as shipped": [], "thesis": THESIS,
           f"R {flip}": [f"entrainment.grain_radius='{flip}'"],
           "erosion at rest": THESIS[:1], "horizontal depth": THESIS[1:2],
           "energy inclusion": THESIS[2:]}
    geometry = thesis_geometry(scene)[0]
    if geometry:
        out |= {"thesis geometry": geometry, "thesis + geometry": THESIS + geometry}
    return out


def run(scene):
    p = scene.path()
    r = simulate_chunked(p, scene.initial_state(p), scene.params(), scene.config(), n_chunks=4)
    return outputs.summary(scene, r)


def fmt(v):
    return "—" if v is None else f"{v:.3g}" if abs(v) >= 1e4 else f"{v:.4g}"


def geometry_table(scenes) -> list[str]:
    """What `thesis_geometry` sets beside what each scene ships."""
    rows = ["| case | width (m) | source depth, slope-normal mean (m) | erodible layers (m) |",
            "|---|---|---|---|"]
    for scene in scenes:
        overrides, rule = thesis_geometry(scene)
        w = scene.data["width"]
        widths = (f"{min(w['widths_m']):g}-{max(w['widths_m']):g}" if w["widths_m"]
                  else f"{w['width_m']:.4g}")
        layers = ", ".join(f"{z['thickness_m']:g}" for z in scene.data["entrainment"]["zones"])
        if not overrides:
            rows.append(f"| {scene.data['scene']['name']} | {widths} | "
                        f"{rule['shipped_source_depth_m']:.3g} | {layers} (as the rules) |")
            continue
        rows.append(f"| {scene.data['scene']['name']} | {widths} → {rule['width_m']:.4g} | "
                    f"{rule['shipped_source_depth_m']:.3g} → {rule['source_depth_m']:.3g} | "
                    f"{layers} → {', '.join(f'{z:g}' for z in rule['layers_m'])} |")
    return rows


def main():
    head = "| case | reading | " + " | ".join(QUANTITIES) + " | stopped |"
    rows = [head, "|" + "---|" * (len(QUANTITIES) + 3)]
    t0 = time.perf_counter()
    scenes = [s for s in map(sc.load, sorted(ROOT.glob("*.toml"))) if s.law() is not None]
    print("\n".join(geometry_table(scenes)) + "\n")
    for base in scenes:
        path = Path(base.source)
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
