"""Where a case's final volume grows with the number of slices: the same case at N equal
slices and at K N, each group of K fine slices set against the coarse slice that held the
same part of the source (equal slices nest: coarse slice j is fine slices jK .. jK + K - 1
at the start), and the mass's rear and front against time.

    python benchmarks/volume_by_part.py [--case cases/tsing_shan_1990.toml] [--slices 30]
        [--factors 2,4,8] [--set KEY=VALUE ...] [--out FILE.json]

Every run takes `--set`'s overrides (default: `numerics.implicit_newton=4`, the step that
stays reproducible at many slices, docs/hard_cases.md) and a budget of 400,000 steps.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine

import jaxflow as jf
import jaxflow.scene as jscene

TSING_SHAN = Path(__file__).parent.parent / "cases" / "tsing_shan_1990.toml"
BUDGET = "numerics.max_steps=400000"


def run(case: Path, n: int, overrides: list[str]) -> jf.RunoutResult:
    scene = jscene.load(case).with_overrides(overrides + [BUDGET, f"source.n_slices={n}",
                                                          "source.end_fraction=0"])
    return jf.simulate(scene.path(), scene.initial_state(), scene.params(), scene.config())


def by_part(case: Path, n: int, factors, overrides, times_s=(11, 21, 31, 51)) -> dict:
    coarse = run(case, n, overrides)
    out = {"case": case.stem, "n_slices": n, "overrides": overrides, "runs": []}
    t = np.asarray(coarse.t)
    at = [int(np.argmin(np.abs(t - s))) for s in times_s]
    for k in (1, *factors):
        r = coarse if k == 1 else run(case, k * n, overrides)
        v = np.asarray(r.final.volume).reshape(n, k).sum(1)
        x = np.asarray(r.x)
        out["runs"].append({
            "n_slices": k * n, "final_volume_m3": float(r.final_volume_m3),
            "runout_distance_m": float(r.runout_distance_m),
            "ran_out_of_steps": bool(r.ran_out_of_steps),
            "part_volume_m3": v.tolist(),  # rear to front, per coarse slice's part
            "rear_m": {f"{t[i]:g}": float(x[i, 0]) for i in at},
            "front_m": {f"{t[i]:g}": float(x[i, -1]) for i in at}})
        print(out["runs"][-1]["n_slices"], out["runs"][-1]["final_volume_m3"], flush=True)
    base = np.asarray(out["runs"][0]["part_volume_m3"])
    for r in out["runs"]:
        r["part_gain_over_coarse_m3"] = (np.asarray(r["part_volume_m3"]) - base).tolist()
    return out


def table(res: dict) -> str:
    runs, n = res["runs"], res["n_slices"]
    thirds = [slice(0, n // 3), slice(n // 3, 2 * n // 3), slice(2 * n // 3, n)]
    lines = ["| slices | final volume (m3) | runout (m) | extra over N, rear / middle / front "
             "third of the source (m3) | rear at " + ", ".join(runs[0]["rear_m"]) + " s (m) | "
             "front at the same (m) |", "|---|---|---|---|---|---|"]
    for r in runs:
        gain = np.asarray(r["part_gain_over_coarse_m3"])
        lines.append(
            f"| {r['n_slices']}{' (ran out of steps)' if r['ran_out_of_steps'] else ''} | "
            f"{r['final_volume_m3']:.0f} | {r['runout_distance_m']:.1f} | "
            + " / ".join(f"{gain[s].sum():+.0f}" for s in thirds) + " | "
            + ", ".join(f"{v:.1f}" for v in r["rear_m"].values()) + " | "
            + ", ".join(f"{v:.1f}" for v in r["front_m"].values()) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", type=Path, default=TSING_SHAN)
    ap.add_argument("--slices", type=int, default=30)
    ap.add_argument("--factors", default="2,4,8")
    ap.add_argument("--set", dest="overrides", action="append", default=None,
                    metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    factors = [int(f) for f in a.factors.split(",")]
    overrides = a.overrides if a.overrides is not None else ["numerics.implicit_newton=4"]
    res = {"machine": machine(), **by_part(a.case, a.slices, factors, overrides)}
    if a.out:
        a.out.write_text(json.dumps(res, indent=1))
    print(table(res))


if __name__ == "__main__":
    main()
