"""Probabilistic runout at scale: `jaxflow ensemble` on Tsing Shan (cases/tsing_shan_1990.toml,
a reconstruction from the thesis's text) against the same members run one `simulate` call
at a time in a user's loop, and the same ensemble in two processes of JAX's multi-process
runtime on this one machine (one per core). docs/benchmarks.md, "Ensembles".

    python benchmarks/ensemble_tsing_shan.py [--n 1000] [--parts cli,loop,processes]
                                             [--out FILE.json]

Members: φ_b ~ normal(30, 2) deg and α0 mean ~ normal(23, 2) deg, seed 1. `cli` and
`processes` are fresh `jaxflow ensemble` processes (their `members_per_s` counts the
members' runs, their wall time everything); `loop` builds each member's scene with
`Scene.with_overrides` and calls one jitted `simulate` (compiled once), as a user would, and
checks that each member's runout is the ensemble's.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine

import jaxflow as jf
from calibrate.ensemble import draw_members, parse_vary
from jaxflow import scene as jscene

ROOT = Path(__file__).parent.parent
CASE = ROOT / "cases" / "tsing_shan_1990.toml"
VARY = ["basal.friction_deg=normal(30,2)", "entrainment.alpha0_mean_deg=normal(23,2)"]
SEED = 1


def _ensemble_argv(n: int, out: Path) -> list[str]:
    argv = [sys.executable, "-m", "jaxflow.cli", "ensemble", str(CASE), "--out", str(out),
            "--n", str(n), "--seed", str(SEED)]
    for v in VARY:
        argv += ["--vary", v]
    return argv


def cli(n: int, tmp: Path, processes: int = 1) -> dict:
    """`jaxflow ensemble` in `processes` fresh processes (joined on localhost)."""
    out = tmp / f"ensemble_{processes}"
    argv = _ensemble_argv(n, out)
    if processes > 1:
        with socket.socket() as free:
            free.bind(("localhost", 0))
            port = free.getsockname()[1]
        argvs = [argv + ["--coordinator", f"localhost:{port}", "--num-processes",
                         str(processes), "--process-id", str(i)] for i in range(processes)]
    else:
        argvs = [argv]
    t0 = time.perf_counter()
    env = {**os.environ, "JAXFLOW_CACHE_DIR": str(tmp / "cache")}  # compiled once, here
    procs = [subprocess.Popen(a, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for a in argvs]
    if any(p.wait() for p in procs):
        raise RuntimeError(f"jaxflow ensemble in {processes} processes failed")
    wall = time.perf_counter() - t0
    data = json.loads((out / "ensemble.json").read_text())
    return {"processes": processes, "wall_s": wall, "members_per_s": data["members_per_s"],
            "run_s": data["run_s"], "compile_s": data["compile_s"],
            "runout_q50_m": data["outputs"]["runout_distance_m"]["q50"],
            "runouts_m": [m["runout_distance_m"] for m in data["members"]]}


def loop(n: int) -> dict:
    """The members one `simulate` call at a time: a scene per member, one compiled run."""
    vary = parse_vary(VARY)
    members = draw_members(vary, n, SEED)
    base = jscene.load(CASE)
    path, state, config = base.path(), base.initial_state(), base.config()
    run = jax.jit(lambda p: jf.simulate(path, state, p, config).runout_distance_m)
    t0 = time.perf_counter()
    run(base.params()).block_until_ready()
    compile_s = time.perf_counter() - t0
    runouts = []
    t0 = time.perf_counter()
    for row in members:
        scene = base.with_overrides([f"{k}={v!r}" for k, v in zip(vary, row.tolist(), strict=True)])
        runouts.append(float(run(scene.params())))
    run_s = time.perf_counter() - t0
    return {"members_per_s": n / run_s, "run_s": run_s, "compile_s": compile_s,
            "runouts_m": runouts}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--parts", default="cli,loop,processes")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    parts = args.parts.split(",")
    out = {"machine": machine(), "n": args.n, "vary": VARY, "seed": SEED}
    with tempfile.TemporaryDirectory() as tmp:
        if "cli" in parts:
            out["cli"] = cli(args.n, Path(tmp))
        if "loop" in parts:
            out["loop"] = loop(args.n)
        if "processes" in parts:
            out["processes"] = cli(args.n, Path(tmp), processes=2)
    runs = [out[k]["runouts_m"] for k in ("cli", "loop", "processes") if k in out]
    if len(runs) > 1:
        out["max_runout_difference_m"] = float(max(np.max(np.abs(np.subtract(r, runs[0])))
                                                   for r in runs[1:]))
    for k in ("cli", "loop", "processes"):
        if k in out:
            print(f"{k:10s} {out[k]['members_per_s']:.3f} members/s  run {out[k]['run_s']:.1f} s"
                  f"  compile {out[k]['compile_s']:.1f} s"
                  + (f"  wall {out[k]['wall_s']:.1f} s" if "wall_s" in out[k] else ""))
    if "max_runout_difference_m" in out:
        print(f"largest difference of a member's runout between the ways: "
              f"{out['max_runout_difference_m']:.3g} m")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
