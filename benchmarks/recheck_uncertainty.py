"""Recompute the uncertainty notes of stored back-analyses with the current
`calibrate.laplace` (its checks grow as cases teach us), at each stored optimum.

    python benchmarks/recheck_uncertainty.py [--cases a,b]

Reads and updates cases/calibrated.json: `standard_errors`, `identifiable`, `notes`,
`correlation`, and `notes_recomputed` (the date). The optimum itself is not refitted.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

import calibrate as cal
from jaxflow import scene as jscene

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=None)
    ap.add_argument("--file", default=str(ROOT / "cases" / "calibrated.json"))
    a = ap.parse_args()
    path = Path(a.file)
    for name in (a.cases.split(",") if a.cases else list(json.loads(path.read_text()))):
        r = json.loads(path.read_text())[name]
        if "skipped" in r:
            continue
        t0 = time.perf_counter()
        problem = cal.Problem(jscene.load(ROOT / "cases" / f"{name}.toml"), r["free"])
        p = np.array([r["parameters"][k] for k in r["free"]])
        unc = cal.laplace(problem, p)
        results = json.loads(path.read_text())  # re-read: another job may have written
        results[name] |= {
            "standard_errors": dict(zip(r["free"], map(float, unc.standard_errors))),
            "identifiable": bool(unc.identifiable), "notes": list(unc.notes),
            "correlation": np.asarray(unc.correlation).tolist(),
            "notes_recomputed": f"{datetime.date.today()}, laplace at the stored optimum "
                                "(benchmarks/recheck_uncertainty.py; other starts not kept)"}
        path.write_text(json.dumps(results, indent=2))
        print(f"{name}: identifiable {unc.identifiable}, {time.perf_counter() - t0:.0f} s; "
              + " | ".join(unc.notes), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
