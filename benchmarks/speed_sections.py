"""The speed issue's figures in one process: `bench.py`'s speed, NumPy-comparison and
gradients sections (quick mode), then Tsing Shan's warm forward run and bare step with the
erosion bookkeeping on the whole bed (`numerics.bed_window_cells = 0`) and on its window,
alternated twice (docs/benchmarks.md, "Before and after").

    python benchmarks/speed_sections.py --out benchmarks/results/speed_cpu_DATE.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import bench
import jax
from _timing import machine, time_call

import jaxflow as jf


def whole_bed_vs_window(window_cells: int = 128) -> dict:
    rows = {}
    for cells in (0, window_cells, 0, window_cells):
        scene = bench._scene([f"numerics.bed_window_cells={cells}"])
        path, s0, params, cfg = (scene.path(), scene.initial_state(), scene.params(),
                                 scene.config())
        forward = jax.jit(lambda p, cfg=cfg: jf.simulate(path, s0, p, cfg).final.x)
        steps, st = bench._step_program(scene, 500)
        moving = steps(steps(st))  # ~50 s into the run: every effect active
        row = rows.setdefault(str(cells), {"forward_warm_s": [], "step_us": []})
        row["forward_warm_s"].append(time_call(forward, params, repeats=3)["warm_min_s"])
        row["step_us"].append(time_call(steps, moving, repeats=3)["warm_min_s"] / 500 * 1e6)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    out = {"machine": machine(), "speed": bench.speed(True),
           "vs_numpy": bench.runout_vs_numpy(True), "gradients": bench.gradients(True),
           "whole_bed_vs_window": whole_bed_vs_window()}
    out["total_s"] = time.perf_counter() - t0
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({k: out[k] for k in ("speed", "vs_numpy", "whole_bed_vs_window")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
