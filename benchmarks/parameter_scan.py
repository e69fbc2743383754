"""One free parameter of a case scanned finely around its shipped value: runout, final
volume and max front velocity, the front's final position against the profile's slope
breaks, and the local elasticity between neighbouring points beside the autodiff one. It
shows where an output's response changes within a few per cent of the parameter, the
scale at which `jaxflow sensitivity` compares autodiff with central differences
(docs/calibration.md, "Non-smooth outputs"). With `--per-slice`, also the volume each slice
gained by the end of each run: where the final volume's local elasticity dips, the slice
whose gain broke its trend is the one to look at. The cases' profiles are reconstructions
from the thesis's text (cases/README.md).

    python benchmarks/parameter_scan.py --case cases/tsing_shan_1990.toml \
        --key basal.friction_deg --span 0.02 --points 41 --out FILE.json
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

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine

from calibrate import OUTPUTS, Problem, elasticities, slope_breaks
from jaxflow import scene as jscene

SHOWN = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", required=True)
    ap.add_argument("--key", default="basal.friction_deg", help="a free key (calibrate)")
    ap.add_argument("--span", type=float, default=0.02, help="relative half-width")
    ap.add_argument("--points", type=int, default=41)
    ap.add_argument("--per-slice", action="store_true",
                    help="also each slice's gained volume per run (a run per point)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    scene = jscene.load(args.case)
    problem = Problem(scene)
    if args.key not in problem.free:
        ap.error(f"--key {args.key}: not one of the free keys {problem.free}")
    i = problem.free.index(args.key)
    p0 = problem.p_scene
    run = problem.compiled["outputs"]
    t0 = time.perf_counter()
    rel = np.linspace(-args.span, args.span, args.points)
    ys = []
    for f in rel:
        q = p0.copy()
        q[i] *= 1 + f
        ys.append(np.asarray(run(jnp.asarray(q))))
    ys = np.array(ys)
    seconds = time.perf_counter() - t0
    elast = elasticities(problem, p0)[:, i]
    front0 = float(np.asarray(problem.state0.x)[-1])
    k_run = OUTPUTS.index("runout_distance_m")
    fronts = front0 + ys[:, k_run]
    # the elasticity between neighbouring points, at their midpoints
    mid = (rel[1:] + rel[:-1]) / 2
    local = (np.diff(ys, axis=0) / np.diff(rel)[:, None]) / ys[len(rel) // 2][None, :]
    profile = scene.data["profile"]
    breaks = slope_breaks(profile["x_m"], profile["z_m"], profile["extend_m"])
    out = {"machine": machine(), "case": args.case, "key": args.key, "p0": p0.tolist(),
           "relative_change": rel.tolist(), "outputs": {o: ys[:, OUTPUTS.index(o)].tolist()
                                                        for o in SHOWN},
           "front_final_x_m": fronts.tolist(),
           "slope_breaks": [vars(b) for b in breaks],
           "autodiff_elasticity": {o: float(elast[OUTPUTS.index(o)]) for o in SHOWN},
           "local_elasticity": {"at": mid.tolist(), **{o: local[:, OUTPUTS.index(o)].tolist()
                                                        for o in SHOWN}},
           "seconds": seconds}
    if args.per_slice:
        gain = _gained_per_slice(scene, args.key, p0[i] * (1 + rel))
        out["gained_per_slice_m3"] = gain.tolist()
        # each slice's change between neighbouring points against the median change
        jump = np.diff(gain, axis=0) - np.median(np.diff(gain, axis=0), axis=0)[None, :]
        out["slice_breaking_trend"] = [{"slice": int(np.argmax(np.abs(j))),
                                        "excess_m3": float(j[np.argmax(np.abs(j))])}
                                       for j in jump]
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"{args.key} = {p0[i]:g} x (1 + change), {args.points} runs in {seconds:.1f} s; "
          f"slope breaks at x = {', '.join(f'{b.x_m:g}' for b in breaks)} m")
    print("autodiff elasticity at the shipped value: " + ", ".join(
        f"{o} {out['autodiff_elasticity'][o]:+.3f}" for o in SHOWN))
    print(f"{'change':>8} {'front x (m)':>11} " + " ".join(f"{o[:22]:>22}" for o in SHOWN)
          + "   local elasticity to the next point")
    for j, f in enumerate(rel):
        loc = (" ".join(f"{local[j, OUTPUTS.index(o)]:+7.3f}" for o in SHOWN)
               if j < len(mid) else "")
        if args.per_slice and j < len(mid):
            b = out["slice_breaking_trend"][j]
            loc += f"   slice {b['slice']} {b['excess_m3']:+.1f} m3"
        print(f"{100 * f:+7.2f}% {fronts[j]:11.2f} " + " ".join(
            f"{ys[j, OUTPUTS.index(o)]:22.6f}" for o in SHOWN) + "   " + loc)
    return 0


def _gained_per_slice(scene, key: str, values) -> np.ndarray:
    """The bulked volume each slice gained by the end of the run (m3), one row per value of
    the scene key `key`."""
    import jaxflow as jf

    rows = []
    for v in values:
        s = scene.with_overrides([f"{key}={float(v)!r}"])
        path = s.path()
        r = jf.simulate(path, s.initial_state(path), s.params(), s.config())
        rows.append(np.asarray(r.final.volume) - np.asarray(r.initial.volume))
    return np.array(rows)


if __name__ == "__main__":
    raise SystemExit(main())
