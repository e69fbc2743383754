"""Twin experiments: observations made by the model itself from known parameters.

    python benchmarks/twins.py [--cases tsing_shan_1990,niumian_2008] [--noisy 4]
                               [--optimizer lm|lbfgs|adam] [--truth CASE=V1,V2,V3]
                               [--observations CASE=FILE.json] [--out FILE]

For each case: the "truth" is the scene's parameters (or `--truth CASE=V1,V2,V3`, in the
order of the free keys: alpha0 mean, basal friction, xi); the observations are the scene's own
observation types (same stations, same sds) simulated at the truth, or with
`--observations CASE=FILE.json` those of FILE (the CLI's format; its values are replaced by the
model's at the truth: a designed observation campaign, e.g.
benchmarks/twin_observations/zymoetz_2002.json). Calibration starts
+-30 % away from the truth (alternating signs) and must recover the alpha0 mean, basal
friction and xi to 2 %. With `--noisy K`, K further twins add Gaussian noise of the stated
sds to the observations; the Gauss-Newton standard errors should cover the truth (we count
|error| <= 2 se per parameter). Writes benchmarks/results/twins_cpu.json.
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

import calibrate as cal
from calibrate.problem import simulated_outputs
from calibrate.report import load_observations_file
from jaxflow import scene as jscene

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _timing import machine


def observed_at(problem, truth, noise_seed: int | None = None) -> np.ndarray:
    """The problem's observations simulated at `truth` (user units), with Gaussian noise of
    the stated sds drawn from `noise_seed` (none if None); the final volume's residual is
    in log, so its noise is multiplicative."""
    sim = np.asarray(simulated_outputs(problem.run(jnp.asarray(truth)), problem.obs))
    if noise_seed is None:
        return sim
    noise = np.random.default_rng(noise_seed).normal(size=len(sim)) * np.array(
        [o.sd for o in problem.obs])
    return np.array([s * np.exp(n / o.value) if o.name == "final_volume_m3" else s + n
                     for s, n, o in zip(sim, noise, problem.obs, strict=True)])


def twin(name: str, noise_seed: int | None, max_iter: int, optimizer: str = "lm",
         truth=None, observations: str | None = None) -> dict:
    scene = jscene.load(HERE.parent / "cases" / f"{name}.toml")
    if observations:
        scene = scene.with_observations(load_observations_file(observations), observations)
    problem = cal.Problem(scene)
    truth = problem.p_scene.copy() if truth is None else np.asarray(truth, dtype=float)
    problem = problem.with_values(observed_at(problem, truth, noise_seed))
    signs = np.array([1.0, -1.0, 1.0][: len(truth)])
    start = truth * (1 + 0.3 * signs)
    t0 = time.perf_counter()
    fit = cal.fit(problem, optimizer=optimizer, starts=1, max_iter=max_iter, start_p=start,
                  progress=False)
    unc = cal.laplace(problem, fit.p, fit=fit)
    err = (fit.p - truth) / truth
    se = np.asarray(unc.standard_errors)
    return {"case": name, "noise_seed": noise_seed, "optimizer": optimizer,
            "observations_file": observations,
            "free": list(problem.free), "observations": [o.label for o in problem.obs],
            "truth": truth.tolist(), "start": start.tolist(), "recovered": fit.p.tolist(),
            "relative_error": err.tolist(), "standard_errors": se.tolist(),
            "within_2se": (np.abs(fit.p - truth) <= 2 * se).tolist(),
            "misfit": fit.misfit, "iterations": fit.iterations, "converged": fit.converged,
            "identifiable": bool(unc.identifiable), "time_s": time.perf_counter() - t0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="tsing_shan_1990,niumian_2008")
    ap.add_argument("--noisy", type=int, default=0, help="noisy twins per case")
    ap.add_argument("--max-iter", type=int, default=40)
    ap.add_argument("--optimizer", choices=cal.OPTIMIZERS, default="lm")
    ap.add_argument("--truth", action="append", default=[], metavar="CASE=V1,V2,V3",
                    help="the twin's true parameters for CASE (default: the scene's values)")
    ap.add_argument("--observations", action="append", default=[], metavar="CASE=FILE.json",
                    help="the observation types, stations and sds of CASE's twin")
    ap.add_argument("--out", default=str(HERE / "results" / "twins_cpu.json"))
    a = ap.parse_args()
    truths = {}
    for item in a.truth:
        case, _, values = item.partition("=")
        truths[case] = [float(v) for v in values.split(",")]
    designs = dict(item.partition("=")[::2] for item in a.observations)
    rows = []
    for name in a.cases.split(","):
        for seed in [None] + list(range(a.noisy)):
            r = twin(name, seed, a.max_iter, a.optimizer, truths.get(name), designs.get(name))
            rows.append(r)
            print(f"{name} noise={seed}: error {np.round(100 * np.array(r['relative_error']), 3)} %"
                  f", se {np.round(r['standard_errors'], 4)}, within 2 se {r['within_2se']}, "
                  f"{r['iterations']} it, {r['time_s']:.0f} s", flush=True)
            Path(a.out).write_text(json.dumps({"machine": machine(), "twins": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
