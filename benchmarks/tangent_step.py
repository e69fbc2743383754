"""What a step's forward-mode tangents cost: Tsing Shan's bare step (a scan of steps, no
save loop, the state carried as `simulate` carries it: bench.py's `_step_program`) as it
is, with one tangent (a jvp in φ_b), and with three (the jvp vmapped over the basis of
φ_b, ξ and a third parameter, as `jax.jacfwd` and the calibration's Jacobian run it), per
step and in fusions; for the scene as shipped, with
the slices' odd-even correction (`numerics.odd_even_damping = 1`) and with extrapolated
free ends (`numerics.extrapolated_ends`), and for the bare scheme (no entrainment,
isotropic pressure, no energy form, no curvature); with `--by-effect`, for the scene with
one effect changed at a time; with `--by-window`, for the scene with each size of the
erosion bookkeeping's window; with `--by-slices`, for the scene at 10 to 100 slices.
Timings alternate
between all the programs of all the scenes, round by round (least of `--repeats`).

    python benchmarks/tangent_step.py --out benchmarks/results/tangent_step_cpu.json
    python benchmarks/tangent_step.py --by-effect --out FILE.json
    python benchmarks/tangent_step.py --by-window --out FILE.json
    python benchmarks/tangent_step.py --by-slices --out FILE.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import bench
import equinox as eqx
import jax
import jax.numpy as jnp
from _timing import machine

import jaxflow as jf

SCENES = {"as shipped": [],
          "as shipped, odd-even correction": ["numerics.odd_even_damping=1"],
          "as shipped, rear extrapolated": ["numerics.extrapolated_ends='rear'"],
          "as shipped, both ends extrapolated": ["numerics.extrapolated_ends='both'"],
          "bare scheme": ["entrainment.law='none'", "effects.earth_pressure='isotropic'",
                          "effects.energy_form=false", "effects.curvature=false"]}
# --by-effect: one effect changed at a time, to see whose tangents cost what
BY_EFFECT = {"as shipped": [],
             "no entrainment": ["entrainment.law='none'"],
             "constant-rate law (the bookkeeping, no rate table)": [
                 "entrainment.law='constant'", "entrainment.rate_mps=0.01"],
             "no energy form": ["effects.energy_form=false"],
             "isotropic pressure": ["effects.earth_pressure='isotropic'"],
             "no curvature": ["effects.curvature=false"]}
# --by-window: the erosion bookkeeping's window (numerics.bed_window_cells; Tsing Shan has
# 750 cells, so 1024 is the whole bed, with no window switch)
BY_WINDOW = {f"bed_window_cells = {n}" + (" (as shipped)" if n == 128 else
                                          " (the whole bed)" if n == 1024 else ""):
             [f"numerics.bed_window_cells={n}"] for n in (64, 128, 512, 1024)}
# --by-slices: the scene at several slice counts, to part a step's cost that grows with the
# slices from the cost of its kernels' number
BY_SLICES = {f"n_slices = {n}" + (" (as shipped)" if n == 30 else ""): [f"source.n_slices={n}"]
             for n in (10, 30, 60, 100)}


def programs(overrides, n_steps):
    scene = bench._scene(overrides)
    path, s0 = scene.path(), scene.initial_state()
    params = jf.prepare(path, scene.params())
    cfg = scene.config()

    def run(theta, s):  # φ_b, ξ and the internal friction angle as the parameters
        p = eqx.tree_at(lambda a: (a.basal_friction_rad, a.turbulence_ms2,
                                   a.internal_friction_rad), params, tuple(theta))
        return bench.bare_steps(path, p, cfg, s, n_steps)

    theta = jnp.array([float(params.basal_friction_rad), float(params.turbulence_ms2),
                       float(params.internal_friction_rad)])
    basis = jnp.eye(3)
    primal = jax.jit(lambda s: run(theta, s))
    one = jax.jit(lambda s: jax.jvp(lambda th: run(th, s).x, (theta,), (basis[0],)))
    three = jax.jit(lambda s: jax.vmap(lambda t: jax.jvp(lambda th: run(th, s).x, (theta,),
                                                         (t,)), out_axes=(None, 0))(basis))
    moving = primal(primal(primal(s0)))  # well into the run: every effect active
    return {"primal": primal, "one tangent": one, "three tangents": three}, moving


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    by = ap.add_mutually_exclusive_group()
    by.add_argument("--by-effect", action="store_true", help="the scene with one effect "
                    "changed at a time (BY_EFFECT) instead of SCENES")
    by.add_argument("--by-window", action="store_true", help="the scene with each size of "
                    "the erosion bookkeeping's window (BY_WINDOW) instead of SCENES")
    by.add_argument("--by-slices", action="store_true", help="the scene at each slice count "
                    "of BY_SLICES instead of SCENES")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = {"machine": machine(), "steps": args.steps, "scenes": {}}
    compiled = {}
    scenes = (BY_EFFECT if args.by_effect else BY_WINDOW if args.by_window
              else BY_SLICES if args.by_slices else SCENES)
    for label, overrides in scenes.items():
        progs, moving = programs(overrides, args.steps)
        out["scenes"][label] = {
            k: {"fusions": f.lower(moving).compile().as_text().count(" fusion("),
                "us_per_step": []} for k, f in progs.items()}
        for f in progs.values():
            jax.block_until_ready(f(moving))
        compiled[label] = progs, moving
    for _ in range(args.repeats):  # every program of every scene in turn, round by round
        for label, (progs, moving) in compiled.items():
            for k, f in progs.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(moving))
                out["scenes"][label][k]["us_per_step"].append(
                    (time.perf_counter() - t0) / args.steps * 1e6)
    for label, row in out["scenes"].items():
        for r in row.values():
            r["us_per_step_min"] = min(r["us_per_step"])
        print(label, {k: (round(r["us_per_step_min"], 1), r["fusions"]) for k, r in row.items()},
              flush=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
