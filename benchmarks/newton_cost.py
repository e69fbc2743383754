"""What the Newton steps of the implicit interslice step (`numerics.implicit_newton`) and a
larger C cost: each case's forward run at the default and at each setting, compiled side by
side in one process and timed alternately (the least of `--rounds` warm runs), with its
steps and its runout, final volume and max front velocity. Their accuracy against the
converged reference is `benchmarks/accuracy.py --candidate` (docs/benchmarks.md, "Newton
steps and a larger C").

    python benchmarks/newton_cost.py [--cases a,b] [--setting "KEY=VALUE ..." ...]
        [--rounds 5] [--jacobian] [--out FILE.json]

`--jacobian` also times the calibration's forward-mode Jacobian of the residuals (the
program `jaxflow calibrate` and `jaxflow posterior` evaluate at every iteration and
leapfrog step) at the scene's own parameters, for the cases with observations.

The profiles are reconstructions from the thesis's text (cases/README.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _timing import machine  # noqa: E402

import calibrate as cal  # noqa: E402
from jaxflow import scene, simulate  # noqa: E402

SETTINGS = ("", "numerics.implicit_newton=2", "numerics.cfl=0.4 numerics.implicit_newton=2",
            "numerics.cfl=0.6 numerics.implicit_newton=2",
            "numerics.cfl=0.8 numerics.implicit_newton=3")


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _figures(result) -> dict:
    """The run's steps and main outputs (the values a setting's price buys)."""
    return {"steps": result.final.steps, "runout_m": result.runout_distance_m,
            "final_volume_m3": result.final_volume_m3,
            "max_front_velocity_mps": result.max_front_velocity_mps}


def programs(case: str, settings, jacobian: bool) -> dict:
    base = scene.load(HERE.parent / "cases" / f"{case}.toml")
    out = {}
    for text in settings:
        s = base.with_overrides(text.split())
        path = s.path()
        run = jax.jit(lambda p, s0, cfg=s.config(), path=path: _figures(simulate(path, s0, p,
                                                                              cfg)))
        args = (s.params(), s.initial_state(path))
        figures, first = _timed(run, *args)
        out[text or "default"] = {"run": run, "args": args, "compile_and_first_s": first,
                                  **{k: (int(v) if k == "steps" else float(v))
                                     for k, v in figures.items()}}
        if jacobian and s.data["observations"]:
            problem = cal.Problem(s)
            z = problem.to_z(problem.p_scene)
            jac = problem.compiled["residuals_and_jacobian"]
            out[text or "default"]["jacobian"] = (jac, z, _timed(jac, z)[1])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="tsing_shan_1990,usgs_flume_2009,niumian_2008")
    ap.add_argument("--setting", action="append", default=None, metavar='"KEY=VALUE ..."',
                    help="overrides separated by spaces; '' is the case as shipped")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--jacobian", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    settings = SETTINGS if a.setting is None else a.setting
    rows = []
    for case in a.cases.split(","):
        progs = programs(case, settings, a.jacobian)
        best = {k: float("inf") for k in progs}
        best_jac = dict.fromkeys(progs, float("inf"))
        for _ in range(a.rounds):
            for k, p in progs.items():
                best[k] = min(best[k], _timed(p["run"], *p["args"])[1])
                if "jacobian" in p:
                    jac, z, _ = p["jacobian"]
                    best_jac[k] = min(best_jac[k], _timed(jac, z)[1])
        for k, p in progs.items():
            row = {"case": case, "setting": k, "steps": p["steps"], "warm_s": best[k],
                   "us_per_step": 1e6 * best[k] / p["steps"],
                   "compile_and_first_s": p["compile_and_first_s"],
                   **{o: p[o] for o in ("runout_m", "final_volume_m3",
                                        "max_front_velocity_mps")}}
            if "jacobian" in p:
                row.update(jacobian_warm_s=best_jac[k], jacobian_compile_and_first_s=p[
                    "jacobian"][2])
            print(json.dumps(row), flush=True)
            rows.append(row)
    if a.out:
        Path(a.out).write_text(json.dumps({"machine": machine(), "rounds": a.rounds,
                                           "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
