"""Every shipped case with its free ends moving with the slices' velocities extrapolated to
them (`numerics.extrapolated_ends`, docs/model.md §2 item 2), against the same equal
slices with the ends moving with their slices: at the scene's slices (30; the flume 20)
and at twice as many, at the scene's numerics. Runout, final volume and max front speed
against the case's converged run (the reference of `rear_grading.py`), with the steps;
`--set` adds overrides to every run (Newton steps, to go beyond twice the slices).

    python benchmarks/extrapolated_ends.py --out benchmarks/results/extrapolated_ends_cpu.json
    python benchmarks/extrapolated_ends.py --factors 1,2,4 --set numerics.implicit_newton=4 \
        --out benchmarks/results/extrapolated_ends_newton_cpu.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(Path(__file__).parent))
from rear_grading import OUTPUTS, ROOT, against, references, write

import jaxflow as jf
from jaxflow import scene as jscene

ENDS = ("none", "rear", "both")


def run(case: str, ends: str, factor: int, overrides: list[str]) -> dict:
    base = jscene.load(ROOT / "cases" / f"{case}.toml")
    n = factor * int(base.data["source"]["n_slices"])
    s = base.with_overrides([f"source.n_slices={n}", f"numerics.extrapolated_ends={ends!r}",
                             "numerics.max_steps=600000"] + overrides)
    r = jax.jit(jf.simulate)(s.path(), s.initial_state(), s.params(), s.config())
    values = {k: float(get(r)) for k, get in OUTPUTS.items()}
    return {"case": case, "extrapolated_ends": ends, "n_slices": n, **values,
            "steps": int(r.steps_taken), "ran_out_of_steps": bool(r.ran_out_of_steps)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--factors", default="1,2", help="multiples of the scene's slices")
    ap.add_argument("--set", action="append", default=[], dest="overrides",
                    help="a scene override for every run (numerics.implicit_newton=4, ...)")
    args = ap.parse_args(argv)
    factors = [int(f) for f in args.factors.split(",")]
    write(args.out, [against(run(case, ends, k, args.overrides), ref, f"{k}x {ends:5s}")
                     for case, ref in references().items() for k in factors for ends in ENDS])
    return 0


if __name__ == "__main__":
    sys.exit(main())
