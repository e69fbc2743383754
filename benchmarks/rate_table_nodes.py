"""The rolling law's quadrature nodes inside the per-run rate table (`numerics.n_alpha`,
`numerics.n_time`): for every shipped case with the rolling law, the largest error they leave on
the tabulated E against a tight table (48 x 48 nodes) of the same grid, over the table's
largest E and relative where E exceeds 1e-3 of it; the largest relative difference from
24 x 16 nodes (the t(alpha0) nodes' part where the alpha0 nodes are the same); and the warm time of the table's build alone (least of
`--repeats`, all settings of a case alternated round by round).

    python benchmarks/rate_table_nodes.py --out benchmarks/results/rate_table_nodes_cpu.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from _timing import machine

import jaxflow as jf
from jaxflow import scene as jscene
from jaxflow._rate import RateTable

ROOT = Path(__file__).resolve().parent.parent
SETTINGS = ((24, 16), (24, 8), (24, 6), (16, 8), (48, 48))  # (n_alpha, n_time); last: reference


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = {"machine": machine(), "cases": {}}
    for case in sorted((ROOT / "cases").glob("*.toml")):
        scene = jscene.load(case)
        law = scene.params().law
        if not isinstance(law, jf.RollingLaw):
            continue
        slope_max = float(scene.path().max_slope_rad())
        per_decade, n_slope = law.table
        builds = {s: jax.jit(lambda bed, s=s: RateTable.build(
            bed, slope_max, per_decade=per_decade, n_slope=n_slope, n_alpha=s[0],
            n_time=s[1]).log_rate) for s in SETTINGS}
        rates = {s: np.exp(np.asarray(f(law.bed))) - RateTable.FLOOR for s, f in builds.items()}
        times = {s: [] for s in SETTINGS}
        for _ in range(args.repeats):
            for s, f in builds.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(law.bed))
                times[s].append(time.perf_counter() - t0)
        ref = rates[SETTINGS[-1]]
        big = ref > 1e-3 * ref.max()
        same_alpha = rates[(24, 16)]  # the t(alpha0) nodes alone, where E > 1e-9 of its max
        seen = same_alpha > 1e-9 * same_alpha.max()
        row = out["cases"][case.stem] = {}
        for na, nt in SETTINGS[:-1]:
            err = np.abs(rates[(na, nt)] - ref)
            row[f"{na}/{nt}"] = {"max_error_over_max_E": float(err.max() / ref.max()),
                                 "max_rel_difference_from_24/16": float(np.max(np.abs(
                                     rates[(na, nt)][seen] / same_alpha[seen] - 1))),
                                 "max_rel_error_where_E_above_1e-3_max": float(
                                     np.max(err[big] / ref[big])),
                                 "build_ms": 1e3 * min(times[(na, nt)])}
        print(case.stem, {k: (f"{v['max_error_over_max_E']:.1e}",
                              f"{v['max_rel_error_where_E_above_1e-3_max']:.1e}",
                              f"{v['max_rel_difference_from_24/16']:.1e}",
                              round(v["build_ms"], 1)) for k, v in row.items()}, flush=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
