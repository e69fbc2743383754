"""How many of `jaxflow sensitivity`'s smoothness checks each shipped case flags (autodiff
against central differences at ±0.1 % and ±1 %, docs/calibration.md), with the scene as
shipped and with `--set` overrides: one `jaxflow sensitivity` process per case, one case
after another, each with the large step budget; the flags of each report's
sensitivity.json counted, all of them and those on runout, final volume and max front
speed, with those a slope break explains.

    python benchmarks/smoothness_flags.py --out benchmarks/results/smoothness_flags_cpu.json \
        [--set 'numerics.extrapolated_ends="rear"' ...]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine
from schemes import CASES

from calibrate.fit import MAIN_OUTPUTS

ROOT = Path(__file__).resolve().parent.parent


def flags(case: str, overrides: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = ["jaxflow", "sensitivity", str(ROOT / "cases" / f"{case}.toml"),
               "--set", "numerics.max_steps=400000", "--out", str(Path(tmp) / "report")]
        for o in overrides:
            cmd += ["--set", o]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        wall = time.perf_counter() - t0
        data = json.loads((Path(tmp) / "report" / "sensitivity.json").read_text())
    rough = data["rough"]
    main = [f for f in rough if any(f"d ln {o} /" in f for o in MAIN_OUTPUTS)]
    n_checks = len(data["outputs"]) * len(data["parameters"]) * len(data["central_differences"])
    return {"case": case, "checks": n_checks, "flagged": len(rough), "main": len(main),
            "main_slope_break": sum("slope break" in f for f in main), "rough": rough,
            "wall_s": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--set", action="append", default=[], dest="overrides",
                    help="a scene override for every case, as `jaxflow sensitivity --set`")
    args = ap.parse_args(argv)
    rows = []
    for case in CASES:
        rows.append(flags(case, args.overrides))
        r = rows[-1]
        print(f"{case:16s} {r['flagged']:3d} of {r['checks']}, main {r['main']} "
              f"({r['main_slope_break']} slope break) {r['wall_s']:.0f} s", flush=True)
    total = {k: sum(r[k] for r in rows) for k in ("checks", "flagged", "main", "main_slope_break")}
    print("total", total)
    Path(args.out).write_text(json.dumps({"machine": machine(), "overrides": args.overrides,
                                          "total": total, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
