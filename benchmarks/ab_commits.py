"""A commit against another on Tsing Shan as shipped: the warm forward run (200 s
simulated, the rate table built inside it), the bare step (a scan of 500 steps ~50 s into
the run, the state prepared outside it), the rate table's build alone, the compile time of
the forward run, the forward-mode Jacobian of runout, final volume and max front speed in
phi_b, xi and the alpha0 mean (and in the alpha0 mean alone) with its compile time, and the
results they give. Each round runs one fresh process per commit,
the commits alternating, so both see the same machine; a figure is the least over the
rounds (within a process, the least of 5 calls).

    python benchmarks/ab_commits.py --base d5186f4 --out benchmarks/results/ab_DATE.json

The base is `git archive`d into a temporary folder and imported from there (PYTHONPATH);
the other side is this working tree.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CASE = ROOT / "cases" / "tsing_shan_1990.toml"


def child() -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxflow as jf
    from jaxflow import scene as jscene

    def least(f, *args, n=5):
        jax.block_until_ready(f(*args))
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            times.append(time.perf_counter() - t0)
        return min(times)

    scene = jscene.load(CASE)
    path, s0, params, cfg = scene.path(), scene.initial_state(), scene.params(), scene.config()
    t0 = time.perf_counter()
    forward = jax.jit(lambda p: jf.simulate(path, s0, p, cfg)).lower(params).compile()
    compile_s = time.perf_counter() - t0
    result = forward(params)
    table = jax.jit(lambda p: jf.prepare(path, p))
    prepared = jf.prepare(path, params)
    from jaxflow import _runout

    if hasattr(_runout, "packed_step"):  # the state as the commit's `simulate` carries it
        step = lambda c, _: (_runout.packed_step(path, prepared, cfg, c, s0), None)
        steps = jax.jit(lambda s: _runout._unpacked(
            jax.lax.scan(step, _runout._packed(s), None, length=500)[0], s0))
    else:
        steps = jax.jit(lambda s: jax.lax.scan(
            lambda s, _: (jf.step(path, prepared, cfg, s), None), s, None, length=500)[0])
    moving = steps(steps(s0))
    # the Jacobian a calibration takes: runout, volume, max front speed in phi_b, xi and the
    # alpha0 mean (jax.jacfwd); and in the alpha0 mean alone
    import equinox as eqx
    import jax.numpy as jnp

    where = lambda p: (p.basal_friction_rad, p.turbulence_ms2, p.law.bed.alpha0.mean_rad)
    outputs = lambda p: (lambda r: jnp.stack([r.runout_distance_m, r.final_volume_m3,
                                              r.max_front_velocity_mps]))(
        jf.simulate(path, s0, p, cfg))
    theta = jnp.stack(where(params))
    t0 = time.perf_counter()
    jac = jax.jit(jax.jacfwd(lambda t: outputs(eqx.tree_at(where, params, tuple(t))))).lower(
        theta).compile()
    jac_compile_s = time.perf_counter() - t0
    jac_alpha = jax.jit(jax.jacfwd(lambda a: outputs(eqx.tree_at(
        lambda p: p.law.bed.alpha0.mean_rad, params, a))))
    return {"forward_warm_s": least(forward, params), "step_us": least(steps, moving) / 500 * 1e6,
            "rate_table_ms": least(table, params) * 1e3, "compile_s": compile_s,
            "jacobian_3_s": least(jac, theta), "jacobian_alpha0_s": least(jac_alpha, theta[2]),
            "jacobian_compile_s": jac_compile_s,
            "jacobian": [[float(v) for v in row] for row in jac(theta)],
            "steps": int(result.steps_taken), "runout_m": float(result.runout_distance_m),
            "final_volume_m3": float(result.final_volume_m3),
            "max_front_velocity_mps": float(result.max_front_velocity_mps)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the commit to compare against")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", required=True)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child()))
        return 0
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "jaxflow"], cwd=ROOT,
                                check=True, capture_output=True, text=True).stdout.strip())
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "archive", args.base, "jaxflow"], cwd=ROOT, check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        trees = {args.base: tmp, head + (" (with uncommitted changes)" if dirty else ""): str(ROOT)}
        runs = {name: [] for name in trees}
        for _ in range(args.rounds):
            for name, tree in trees.items():
                env = {**os.environ, "PYTHONPATH": tree}
                out = subprocess.run([sys.executable, __file__, "--child", "--base", args.base,
                                      "--out", "-"], env=env, check=True, capture_output=True,
                                     text=True, cwd=tmp).stdout
                runs[name].append(json.loads(out.strip().splitlines()[-1]))
                print(name, runs[name][-1], flush=True)
    timed = ("forward_warm_s", "step_us", "rate_table_ms", "compile_s", "jacobian_3_s",
             "jacobian_alpha0_s", "jacobian_compile_s")
    summary = {name: {k: min(r[k] for r in rs) if k in timed else rs[0][k] for k in rs[0]}
               for name, rs in runs.items()}
    from _timing import machine

    report = {"machine": machine(), "rounds": args.rounds, "least": summary, "runs": runs}
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).parent))
    sys.exit(main())
