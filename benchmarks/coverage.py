"""Coverage of the posterior's credible intervals on noisy twins: observations simulated at
known parameters (the scene's), with Gaussian noise of their stated sds, each calibrated by
`jaxflow posterior`'s path (the Levenberg-Marquardt fit, its Gauss-Newton covariance, NUTS
started there); counts the (twin, parameter) pairs whose 90 % interval (5-95 %) holds the
truth, with each twin's R-hat, ESS and divergences (docs/calibration.md, "Coverage").

    python benchmarks/coverage.py [--scene tests/data/twin_small.toml] [--twins 20]
        [--chains 2] [--warmup 40] [--samples 40] [--max-tree-depth 4]
        [--metric adapted|gauss-newton] [--sampler surrogate|solver] [--prior KEY=PRIOR ...]
        [--truth V1,V2,...] [--out FILE.json]

Every twin shares one problem's compiled programs (`Problem.with_values`).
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

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _timing import machine
from twins import observed_at

import calibrate as cal
from calibrate.posterior import METRICS, SAMPLERS, parse_priors, sample
from jaxflow import scene as jscene


def one_twin(problem, truth, seed: int, args, priors) -> dict:
    t0 = time.perf_counter()
    twin = problem.with_values(observed_at(problem, truth, seed))
    best = cal.fit(twin, optimizer="lm", starts=1, max_iter=args.max_iter, start_p=truth,
                   progress=False)
    unc = cal.laplace(twin, best.p, fit=best, linearity_check=False)
    post = sample(twin, best.p, unc.covariance, chains=args.chains, warmup=args.warmup,
                  draws=args.samples, seed=seed, max_tree_depth=args.max_tree_depth,
                  metric=args.metric, priors=priors, sampler=args.sampler)
    q05, q95 = np.quantile(post.flat, [0.05, 0.95], axis=0)
    se = np.asarray(unc.standard_errors)
    return {"seed": seed, "observed": [o.value for o in twin.obs], "optimum": best.p.tolist(),
            "gauss_newton_se": se.tolist(),
            "gauss_newton_covered": (np.abs(best.p - truth) <= 1.645 * se).tolist(),
            "q05": q05.tolist(), "q95": q95.tolist(),
            "covered": ((q05 <= truth) & (truth <= q95)).tolist(),
            "rhat": post.rhat.tolist(), "ess": post.ess.tolist(),
            "divergences": np.asarray(post.chains.divergences).tolist(),
            "acceptance": np.asarray(post.chains.acceptance).tolist(),
            "leapfrog_steps": np.asarray(post.chains.integration_steps).tolist(),
            "gradients": post.points, "forward_runs": post.runs, "sampler": post.sampler,
            "exact_acceptance": (None if post.chains.exact_acceptance is None
                                 else post.chains.exact_acceptance.tolist()),
            "design_points": (post.surrogate or {}).get("design_points"),
            "notes": post.notes, "time_s": time.perf_counter() - t0}


def _truth(text: str, problem) -> np.ndarray:
    """`--truth`'s values (user units, the free keys' order), each inside its key's bounds."""
    try:
        values = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise SystemExit(f"--truth: {text!r} is not a comma-separated list of numbers")
    if values.size != len(problem.free):
        raise SystemExit(f"--truth: {values.size} values for the {len(problem.free)} free keys "
                         f"{', '.join(problem.free)}")
    for key, v in zip(problem.free, values):
        lo, hi = problem.bounds[key]
        if not lo < v < hi:
            raise SystemExit(f"--truth: {key} = {v} lies outside its bounds ({lo}, {hi})")
    return values


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(HERE.parent / "tests" / "data" / "twin_small.toml"))
    ap.add_argument("--twins", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=40)
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--max-tree-depth", type=int, default=4)
    ap.add_argument("--max-iter", type=int, default=20)
    ap.add_argument("--metric", choices=METRICS, default="adapted")
    ap.add_argument("--sampler", choices=SAMPLERS, default="surrogate")
    ap.add_argument("--prior", action="append", default=[], metavar="KEY=PRIOR",
                    help="as jaxflow posterior's --prior (default: uniform in the bounds)")
    ap.add_argument("--truth", default=None, metavar="V1,V2,...",
                    help="the true values of the free keys, in their order and user units "
                         "(default: the scene's)")
    ap.add_argument("--out", default=str(HERE / "results" / "coverage_cpu.json"))
    args = ap.parse_args(argv)
    problem = cal.Problem(jscene.load(args.scene))
    truth = problem.p_scene.copy() if args.truth is None else _truth(args.truth, problem)
    out = {"machine": machine(), "scene": args.scene, "free": list(problem.free),
           "truth": truth.tolist(), "settings": vars(args), "twins": []}
    priors = parse_priors(args.prior, problem.free)
    for seed in range(args.first_seed, args.first_seed + args.twins):
        row = one_twin(problem, truth, seed, args, priors)
        out["twins"].append(row)
        covered = np.array([t["covered"] for t in out["twins"]])
        out["coverage"] = float(covered.mean())
        print(f"twin {seed}: covered {row['covered']}, R-hat {np.round(row['rhat'], 3)}, "
              f"ESS {np.round(row['ess'], 0)}, divergences {row['divergences']}, "
              f"{row['time_s']:.0f} s; so far {covered.sum()} of {covered.size} pairs",
              flush=True)
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
