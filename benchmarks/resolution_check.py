"""The calibration's resolution check on every field case: each case's calibrated parameters
(cases/calibrated.json, from benchmarks/cases_calibration.py) run at its scene's slices and
at 2 and 4 times as many (`calibrate.resolution.resolution_check`), each observation's shift
in its sds, and each run's largest move under a relative change of 1e-9 in every free
parameter. Prints the markdown table of docs/calibration.md, "The resolution check".
Profiles are reconstructions from the thesis's text (cases/README.md).

    python benchmarks/resolution_check.py --out benchmarks/results/resolution_check_cpu.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine

import calibrate as cal
from calibrate.resolution import resolution_check
from jaxflow import scene as jscene

ROOT = Path(__file__).resolve().parent.parent


def check_case(name: str, fitted: dict, factors) -> dict:
    scene = jscene.load(ROOT / "cases" / f"{name}.toml")
    problem = cal.Problem(scene, fitted["free"])
    p = np.array([fitted["parameters"][k] for k in problem.free])
    r = np.asarray(problem.compiled["residuals"](problem.to_z(p)))
    out = {"parameters": fitted["parameters"], "misfit": 0.5 * float(r @ r), "checks": {}}
    for k in factors:
        t0 = time.perf_counter()
        check = resolution_check(problem, p, r, k)
        out["checks"][str(k)] = {**check.as_dict(problem),
                                 "time_s": time.perf_counter() - t0}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="", help="comma-separated (default: every case in "
                    "cases/calibrated.json)")
    ap.add_argument("--factors", default="2,4")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    fitted = json.loads((ROOT / "cases" / "calibrated.json").read_text())
    names = args.cases.split(",") if args.cases else [n for n in fitted
                                                       if "parameters" in fitted[n]]
    factors = [int(k) for k in args.factors.split(",")]
    results = {n: check_case(n, fitted[n], factors) for n in names}
    Path(args.out).write_text(json.dumps({"machine": machine(), "cases": results}, indent=1))
    print(f"| case | observation | at N slices | " + " | ".join(
        f"at {k} N (shift, sd)" for k in factors) + " |")
    print("|---|---|---|" + "---|" * len(factors))
    for n, res in results.items():
        first = res["checks"][str(factors[0])]
        for label, value in first["simulated"].items():
            cells = [f"{c['simulated_finer'][label]:.4g} ({c['shifts_sd'][label]:+.2f})"
                     for c in (res["checks"][str(k)] for k in factors)]
            print(f"| {n} ({first['n_slices']}) | {label} | {value:.4g} | " + " | ".join(cells)
                  + " |")
        misfits = " | ".join(f"{res['checks'][str(k)]['misfit_finer']:.3g}" for k in factors)
        print(f"| {n} | misfit | {res['misfit']:.3g} | {misfits} |")
        moved = " | ".join(f"{res['checks'][str(k)]['perturbed_sd_finer']:.2g}"
                           for k in factors)
        print(f"| {n} | moved by a 1e-9 change (sd) | {first['perturbed_sd']:.2g} | {moved} |")


if __name__ == "__main__":
    main()
