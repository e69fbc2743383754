"""How much a run amplifies a small perturbation, case by case and scheme by scheme.

The save interval is a forced step boundary (the last step of each interval is cut to
land on it), so a run saved 4x as often takes a slightly different step sequence: its
interfaces differ from the plain run's by ~1e-3 m after the first second (the scheme's
first-order time error). A run whose dynamics are stable keeps that difference at that
size; one with a growing mode amplifies it, and its outputs then jump with any small
change of a parameter (docs/calibration.md, "Non-smooth outputs"). Per case and variant:
the largest interface difference at 1 s and over the run, their ratio, and the runout and
final volume of both runs. The cases' profiles are reconstructions from the thesis's text
(cases/README.md).

    python benchmarks/perturbation_growth.py --out FILE.json [--cases a,b] [--variants x,y]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine

import jaxflow as jf
from jaxflow import scene as jscene

CASES = Path(__file__).parent.parent / "cases"
VARIANTS = {  # scene overrides, and RunoutConfig fields that are not scene keys
    "default": ([], {}),
    "odd_even_damping": (["numerics.odd_even_damping=1"], {}),
    "strain_rate_ref_0.2": ([], {"strain_rate_ref": 0.2}),
    "blocks_momentum": (['numerics.scheme="blocks"', "effects.energy_form=false"], {}),
}
FINER = 4  # the second run saves this many times as often


def growth(scene, fields: dict) -> dict:
    path, state0, params = scene.inputs()
    base = dataclasses.replace(scene.config(), **fields)
    runs = [jf.simulate(path, state0, params, dataclasses.replace(base, n_saves=n))
            for n in (base.n_saves, FINER * base.n_saves)]
    coarse, fine = runs
    dx = np.abs(np.asarray(coarse.x) - np.asarray(fine.x)[FINER - 1::FINER]).max(axis=1)
    first = int(np.searchsorted(np.asarray(coarse.t), 1.0))
    return {"max_dx_at_1s_m": float(dx[first]), "max_dx_m": float(dx.max()),
            "growth": float(dx.max() / max(dx[first], 1e-300)),
            "runout_m": [float(r.runout_distance_m) for r in runs],
            "final_volume_m3": [float(r.final_volume_m3) for r in runs]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(sorted(
        p.stem for p in CASES.glob("*.toml") if p.stem != "tsing_shan_sensitivity")))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    variants = args.variants.split(",")
    for v in variants:
        if v not in VARIANTS:
            ap.error(f"--variants {v}: not one of {', '.join(VARIANTS)}")
    rows, t0 = {}, time.perf_counter()
    for case in args.cases.split(","):
        path = CASES / f"{case}.toml"
        if not path.is_file():
            ap.error(f"--cases {case}: no {path}")
        for v in variants:
            overrides, fields = VARIANTS[v]
            r = growth(jscene.load(path).with_overrides(overrides), fields)
            rows.setdefault(case, {})[v] = r
            print(f"{case:16s} {v:20s} max dx at 1 s {r['max_dx_at_1s_m']:.1e} m, over the run "
                  f"{r['max_dx_m']:.1e} m ({r['growth']:7.1f}x); runout {r['runout_m'][0]:.3f} / "
                  f"{r['runout_m'][1]:.3f} m, volume {r['final_volume_m3'][0]:.6g} / "
                  f"{r['final_volume_m3'][1]:.6g} m3", flush=True)
    out = {"machine": machine(), "finer": FINER, "cases": rows,
           "seconds": time.perf_counter() - t0}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
