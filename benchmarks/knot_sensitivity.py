"""Which reconstructed segment decides each case's answer: the derivatives of runout and
final volume with respect to every knot elevation of the case's profile, by forward-mode
autodiff through the run (`calibrate.profile`; docs/calibration.md, "The profile's knots").
The profiles are reconstructions from the thesis's text (cases/README.md).

    python benchmarks/knot_sensitivity.py [--out FILE.json]

Notebook 04 (the case gallery) draws the stored results; run in full mode it recomputes them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine

from calibrate.profile import knot_sensitivities
from jaxflow import scene as jscene

CASES = Path(__file__).parent.parent / "cases"


def case(path: Path) -> dict:
    t0 = time.perf_counter()
    k = knot_sensitivities(jscene.load(path))
    return {"x_m": k.x_m.tolist(), "z_m": k.z_m.tolist(), "outputs": list(k.outputs),
            "values": k.values.tolist(), "per_m": k.per_m.tolist(), "relief_m": k.relief_m,
            "relief_elasticity": k.relief_elasticity.tolist(),
            "seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = {"machine": machine(), "cases": {}}
    for path in sorted(CASES.glob("*.toml")):
        out["cases"][path.stem] = row = case(path)
        el = row["relief_elasticity"]
        print(f"{path.stem:24s} " + "  ".join(
            f"{name}: " + " ".join(f"{e:+.2f}" for e in el[i])
            for i, name in enumerate(row["outputs"])) + f"  ({row['seconds']:.0f} s)")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
