"""Back-analysis of every field case from its own observations (the table in cases/README.md).

    python benchmarks/cases_calibration.py [--cases a,b] [--starts 2] [--max-iter 25]
                                           [--optimizer lm|lbfgs|adam]

For each shipped case with observations: calibrate the default free keys (alpha0 mean,
basal friction, xi; those the case has) from the scene's values and a +-30 % design around
them, the Gauss-Newton standard errors and identifiability at the optimum, and each
observation's fit. Writes cases/calibrated.json (read by notebooks/04_case_gallery.ipynb)
and prints the markdown table of cases/README.md. Profiles are reconstructions
(cases/README.md); the thesis's parameters are the scene values.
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
import jax.numpy as jnp
import numpy as np

import calibrate as cal
from calibrate.problem import simulated_outputs
from jaxflow import scene as jscene

ROOT = Path(__file__).resolve().parent.parent
CASES = ["tsing_shan_1990", "yigong_2000", "niumian_2008", "fjaerland_2004", "faucon_2003",
         "zymoetz_2002", "usgs_flume_2009"]


def calibrate_case(name: str, starts: int, max_iter: int, optimizer: str = "lm") -> dict:
    scene = jscene.load(ROOT / "cases" / f"{name}.toml")
    free = [k for k in cal.DEFAULT_FREE
            if not (k == "basal.turbulence_ms2" and scene.data["basal"]["rheology"] != "voellmy")]
    problem = cal.Problem(scene, free)
    if not problem.obs:
        return {"skipped": "no observations"}
    t0 = time.perf_counter()
    fit = cal.fit(problem, optimizer=optimizer, starts=starts, max_iter=max_iter,
                  start_p=problem.p_scene, spread=0.3, progress=False)
    unc = cal.laplace(problem, fit.p, fit=fit)
    sim = np.asarray(simulated_outputs(problem.run(jnp.asarray(fit.p)), problem.obs))
    sim0 = np.asarray(simulated_outputs(problem.run(jnp.asarray(problem.p_scene)), problem.obs))
    return {
        "free": list(problem.free),
        "parameters": dict(zip(problem.free, map(float, fit.p))),
        "standard_errors": dict(zip(problem.free, map(float, unc.standard_errors))),
        "scene_values": dict(zip(problem.free, map(float, problem.p_scene))),
        "observations": [{"label": o.label, "observed": o.value, "sd": o.sd,
                          "simulated_at_scene_values": float(s0), "simulated_calibrated": float(s)}
                         for o, s0, s in zip(problem.obs, sim0, sim)],
        "misfit": fit.misfit, "misfit_at_scene_values": cal.misfit_of(problem, problem.p_scene),
        "optimizer": optimizer, "starts": starts, "iterations": fit.iterations,
        "converged": fit.converged,
        "identifiable": bool(unc.identifiable), "notes": list(unc.notes),
        "fit_check": dataclasses.asdict(cal.fit_check(problem, fit.residuals)),
        "correlation": np.asarray(unc.correlation).tolist(),
        "time_s": time.perf_counter() - t0,
    }


def short(k: str) -> str:
    return {"entrainment.alpha0_mean_deg": "α0 mean (deg)", "basal.friction_deg": "φ_b (deg)",
            "basal.turbulence_ms2": "ξ (m/s²)"}.get(k, k)


def _fit_cell(check: dict | None) -> str:
    """The goodness of fit in a few words: sum r^2 with its chi-square tail probability
    where there are degrees of freedom, and the residuals beyond 3 sd."""
    if check is None:
        return "—"
    cell = (f"Σr² {check['sum_sq']:.3g}, {check['dof']} dof, p = {check['p_value']:.2g}"
            if check["p_value"] is not None else f"Σr² {check['sum_sq']:.3g}, no dof")
    if check["misses"]:
        cell += "; beyond 3 sd: " + ", ".join(f"{k} {v:+.1f}"
                                              for k, v in check["misses"].items())
    return cell


def markdown(results: dict) -> str:
    done = {name: r for name, r in results.items() if "skipped" not in r}
    lines = ["| case | parameter | calibrated ± se | thesis (scene) |", "|---|---|---|---|"]
    lines += [f"| {name} | {short(k)} | {r['parameters'][k]:.4g} ± "
              f"{r['standard_errors'][k]:.2g} | {r['scene_values'][k]:.4g} |"
              for name, r in done.items() for k in r["free"]]
    lines += ["", "| case | observation | observed ± sd | at thesis values | calibrated |",
              "|---|---|---|---|---|"]
    lines += [f"| {name} | {o['label']} | {o['observed']:.4g} ± {o['sd']:.2g} | "
              f"{o['simulated_at_scene_values']:.4g} | {o['simulated_calibrated']:.4g} |"
              for name, r in done.items() for o in r["observations"]]
    lines += ["", "| case | misfit (thesis → calibrated) | optimizer, starts | iterations | "
              "fit (`calibrate.fit_check`) | identifiable | time (s) | notes |",
              "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if name not in done:
            lines.append(f"| {name} | — | — | — | — | — | — | {r['skipped']} |")
            continue
        lines.append(f"| {name} | {r['misfit_at_scene_values']:.3g} → {r['misfit']:.3g} | "
                     f"{r.get('optimizer', 'lbfgs')}, {r.get('starts', '?')} | "
                     f"{r['iterations']} | {_fit_cell(r.get('fit_check'))} | "
                     f"{r['identifiable']} | {r['time_s']:.0f} | "
                     f"{'; '.join(r['notes'])} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--starts", type=int, default=2)
    ap.add_argument("--max-iter", type=int, default=25)
    ap.add_argument("--optimizer", choices=cal.OPTIMIZERS, default="lm")
    ap.add_argument("--out", default=str(ROOT / "cases" / "calibrated.json"))
    a = ap.parse_args()
    out = Path(a.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    for name in a.cases.split(","):
        print(f"calibrating {name} ...", file=sys.stderr, flush=True)
        results[name] = calibrate_case(name, a.starts, a.max_iter, a.optimizer)
        out.write_text(json.dumps(results, indent=2))  # after each case: a partial run keeps
        print(f"  {name}: {results[name].get('time_s', 0):.0f} s", file=sys.stderr, flush=True)
    print(markdown({k: results[k] for k in CASES if k in results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
