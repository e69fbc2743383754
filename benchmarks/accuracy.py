"""What the default time step costs in accuracy: every shipped case at its defaults against
a converged reference (dt_max 2 ms, C = 0.05: Tsing Shan moves by < 5e-5 from there to
0.5 ms, C = 0.05), same slices. The reference's errors are time-discretisation errors only.

    python benchmarks/accuracy.py [--cases a,b] [--candidate "KEY=VALUE ..." ...]
        [--out FILE.json]

Each `--candidate` (overrides separated by spaces) adds a run per case with those
settings, measured against the same reference. Its times include compilation; what a
setting costs warm is `benchmarks/newton_cost.py`'s.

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

from jaxflow import scene, simulate  # noqa: E402

REFERENCE = ["numerics.dt_max_s=0.002", "numerics.cfl=0.05", "numerics.max_steps=2000000"]
CASES = ("tsing_shan_1990", "usgs_flume_2009", "zymoetz_2002", "niumian_2008", "faucon_2003",
         "fjaerland_2004", "yigong_2000")


def figures(s) -> dict:
    path = s.path()
    t0 = time.perf_counter()
    r = simulate(path, s.initial_state(path), s.params(), s.config())
    jax.block_until_ready(r)
    stations = [o["x_m"] for o in s.data["observations"]["front_velocity_mps"]]
    return {"runout_distance_m": float(r.runout_distance_m),
            "final_volume_m3": float(r.final_volume_m3),
            "max_front_velocity_mps": float(r.max_front_velocity_mps),
            "front_velocity_at_stations_mps": [float(r.front_speed_at(x)) for x in stations],
            "steps": int(r.steps_taken), "cfl_efficiency": float(r.cfl_efficiency),
            "ran_out_of_steps": bool(r.ran_out_of_steps),
            "wall_s_incl_compile": time.perf_counter() - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--candidate", action="append", default=[], metavar='"KEY=VALUE ..."')
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    rows = []
    for case in a.cases.split(","):
        s = scene.load(HERE.parent / "cases" / f"{case}.toml")
        row = {"case": case, "default": figures(s), "reference": figures(s.with_overrides(REFERENCE))}
        ref = row["reference"]
        error = lambda d: {k: (d[k] - ref[k]) / ref[k] for k in
                           ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps")}
        row["relative_error"] = error(row["default"])
        row["candidates"] = []
        for text in a.candidate:
            got = figures(s.with_overrides(text.split()))
            row["candidates"].append({"settings": text, **got, "relative_error": error(got)})
        print(json.dumps(row), flush=True)
        rows.append(row)
    if a.out:
        Path(a.out).write_text(json.dumps({"machine": machine(), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
