"""What ending a run at the stop criterion (`numerics.end_at_stop`) saves and what it
changes: every shipped case run to its t_end_s and ended at its stop, the steps, the warm
time of a run (the least of three) and each output's relative difference (docs/benchmarks.md, "Ending at the
stop"). The profiles are reconstructions from the thesis's text (cases/README.md).

    python benchmarks/end_at_stop.py [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, time_call

import jaxflow as jf
from jaxflow import scene as jscene

CASES = Path(__file__).parent.parent / "cases"
OUTPUTS = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
           "max_erosion_depth_m", "max_flow_height_m", "duration_s")


def run(scene) -> dict:
    path, s0, params, config = (scene.path(), scene.initial_state(), scene.params(),
                                scene.config())

    def outputs(p):
        r = jf.simulate(path, s0, p, config)
        return jnp.stack([getattr(r, k) for k in OUTPUTS]), r.steps_taken, r.final.t

    f = jax.jit(outputs)
    warm_s = time_call(f, params, repeats=3)["warm_min_s"]  # the least of three calls
    y, steps, t = f(params)
    return {"warm_s": warm_s, "steps": int(steps), "t_final_s": float(t),
            **dict(zip(OUTPUTS, map(float, y), strict=True))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = {"machine": machine(), "cases": {}}
    for path in sorted(CASES.glob("*.toml")):
        base = jscene.load(path)
        full, ended = run(base), run(base.with_overrides(["numerics.end_at_stop=true"]))
        diff = {k: abs(ended[k] - full[k]) / max(abs(full[k]), 1e-300) for k in OUTPUTS}
        out["cases"][path.stem] = {"t_end": full, "end_at_stop": ended, "relative_change": diff}
        worst = max(diff, key=diff.get)
        print(f"| {path.stem} | {full['steps']} → {ended['steps']} | {full['warm_s']:.3f} → "
              f"{ended['warm_s']:.3f} s | {ended['t_final_s']:.1f} of {full['t_final_s']:.0f} s"
              f" | {worst} {diff[worst]:.1e} |")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
