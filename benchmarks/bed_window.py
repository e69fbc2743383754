"""What the erosion bookkeeping's window (`numerics.bed_window_cells`) buys: every shipped
case run with the bookkeeping and the per-cell peaks on the whole bed (0) and on windows
from 32, 128 and 512 cells, the warm time of a run (the least of five), with and without
per-cell peaks (`jaxflow run` tracks them, a calibration does not), the largest footprint
of the mass in cells, and the largest difference from the whole bed's run in any saved
interface position or bed elevation (docs/benchmarks.md, "The erosion bookkeeping's
window"). The profiles are reconstructions from the thesis's text (cases/README.md).

    python benchmarks/bed_window.py [--out FILE.json] [--cases tsing_shan_1990,...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, time_call

import jaxflow as jf
from jaxflow import scene as jscene
from jaxflow._runout import CellPeaks

CASES = Path(__file__).parent.parent / "cases"
WINDOWS = (0, 32, 128, 512)


def run(scene, cells: int, peaks: bool):
    path, s0, params = scene.path(), scene.initial_state(), scene.params()
    config = dataclasses.replace(scene.config(), bed_window_cells=cells, track_peaks=peaks)
    if peaks:
        s0 = dataclasses.replace(s0, peaks=CellPeaks.empty(path))
    f = jax.jit(lambda p: jf.simulate(path, s0, p, config))
    timing = time_call(f, params, repeats=5)
    return timing, f(params)


def footprint_cells(result) -> int:
    path = result.path
    q = np.floor((np.asarray(result.x) - float(path.x_edges[0])) / float(path.dx[0]))
    return int(np.max(q[:, -1] - q[:, 0]) + 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    args = ap.parse_args(argv)
    names = args.cases.split(",") if args.cases else [p.stem for p in sorted(CASES.glob("*.toml"))]
    out = {"machine": machine(), "windows": WINDOWS, "cases": {}}
    print("| case | cells | footprint | " + " | ".join(
        f"{'whole bed' if w == 0 else f'{w} cells'} (peaks)" for w in WINDOWS) + " | largest difference |")
    for name in names:
        scene = jscene.load(CASES / f"{name}.toml")
        rows, whole, diff = {}, None, 0.0
        for w in WINDOWS:
            t, r = run(scene, w, False)
            tp, rp = run(scene, w, True)
            rows[w] = {"warm_s": t["warm_min_s"], "compile_and_first_s": t["compile_and_first_s"],
                       "warm_with_peaks_s": tp["warm_min_s"]}
            if w == 0:
                whole, whole_peaks = r, rp
                continue
            diff = max(diff, float(jnp.max(jnp.abs(r.x - whole.x))),
                       float(jnp.max(jnp.abs(r.z_bed - whole.z_bed))),
                       *(float(jnp.max(jnp.where(jnp.isinf(a), 0.0, jnp.abs(a - b))))
                         for a, b in zip(jax.tree.leaves(rp.final.peaks),
                                         jax.tree.leaves(whole_peaks.final.peaks))))
        cells = int(whole.path.z0.shape[0])
        out["cases"][name] = {"cells": cells, "footprint_cells": footprint_cells(whole),
                              "steps": int(whole.steps_taken), "runs": rows,
                              "max_abs_difference": diff}
        print(f"| {name} | {cells} | {footprint_cells(whole)} | " + " | ".join(
            f"{rows[w]['warm_s']:.3f} ({rows[w]['warm_with_peaks_s']:.3f}) s" for w in WINDOWS)
            + f" | {diff:.1e} |", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
