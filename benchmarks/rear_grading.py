"""Every shipped case at its scene's slices (30; the flume 20), with equal slices, with the
rear alone graded (`source.graded_ends = "rear"`) and with both ends graded, end slices of
1/N^2 of the source, at the scene's numerics: runout, final volume and max front speed
against the case's converged run, the finest finished one of
`schemes.py --parts cases_graded_newton` (both ends graded, Newton steps; read from its
results file), with the steps and the warm time (least of 2). docs/model.md §2b.

    python benchmarks/rear_grading.py --out benchmarks/results/rear_grading_cpu.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, time_call

import jaxflow as jf
from jaxflow import scene as jscene

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "benchmarks" / "results" / "schemes_cases_graded_newton_cpu.json"
OUTPUTS = {"runout_distance_m": lambda r: r.runout_distance_m,
           "final_volume_m3": lambda r: r.final_volume_m3,
           "max_front_velocity_mps": lambda r: r.final.max_front_speed}
GRADINGS = {"equal": [], "rear": ["source.graded_ends='rear'"], "both": []}


def references() -> dict:
    """The finest finished run of each case in `REFERENCE`."""
    rows = json.loads(REFERENCE.read_text())["cases_graded_newton"]
    return {r["case"]: r for r in rows if r["n_slices"] == r["reference_slices"]}


def run(case: str, grading: str) -> dict:
    base = jscene.load(ROOT / "cases" / f"{case}.toml")
    n = int(base.data["source"]["n_slices"])
    graded = [] if grading == "equal" else [f"source.end_fraction={1 / n**2!r}"]
    s = base.with_overrides(GRADINGS[grading] + graded + ["numerics.max_steps=400000"])
    path, s0, params, cfg = s.path(), s.initial_state(), s.params(), s.config()
    sim = jax.jit(lambda p: jf.simulate(path, s0, p, cfg))
    r = sim(params)
    values = {k: float(get(r)) for k, get in OUTPUTS.items()}
    return {"case": case, "grading": grading, "n_slices": n, **values,
            "steps": int(r.steps_taken), "ran_out_of_steps": bool(r.ran_out_of_steps),
            "warm_s": time_call(lambda: sim(params).final.x, repeats=2)["warm_min_s"]}


def against(row: dict, ref: dict, label: str) -> dict:
    """`row` with each output's error against the reference run `ref`, printed."""
    row["reference_slices"] = ref["n_slices"]
    for k in OUTPUTS:
        row[f"{k}_error"] = row[k] / ref[k] - 1
    print(f"{row['case']:16s} {label} " + " ".join(
        f"{100 * row[f'{k}_error']:+6.1f}%" for k in OUTPUTS) + f" {row['steps']:7d} steps"
        + (f" {row['warm_s']:.2f} s" if "warm_s" in row else ""), flush=True)
    return row


def write(out: str, rows: list[dict]) -> None:
    Path(out).write_text(json.dumps({"machine": machine(), "reference": str(
        REFERENCE.relative_to(ROOT)), "rows": rows}, indent=1) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    write(args.out, [against(run(case, grading), ref, f"{grading:6s}")
                     for case, ref in references().items() for grading in GRADINGS])
    return 0


if __name__ == "__main__":
    sys.exit(main())
