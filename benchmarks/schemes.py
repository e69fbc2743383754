"""Where the velocities live: the slices (the thesis's scheme) against DAN's boundary blocks
(`numerics.scheme = "blocks"`, docs/model.md §2a), measured as accuracy against time.

1. B3, the dam break on an incline (docs/verification.md), and its 30/20 deg variant, from
   25 to 1600 slices on the slices, on the slices with the odd-even correction
   (`numerics.odd_even_damping = 1`, docs/model.md §2c), on the slices with both free ends
   extrapolated (`numerics.extrapolated_ends = "both"`, docs/model.md §2 item 2) and on
   the blocks: the L1 error of the depth, the front's error as a fraction of its travel,
   the odd-even (checkerboard) part of depth and velocity in the fan, the steps and the
   warm time of the run.
2. Tsing Shan (cases/tsing_shan_1990.toml, a reconstruction from the thesis's text) from
   30 to 800 slices with each scheme: runout, final volume, max front velocity, the
   differences from the same configuration's finest run, the same at C = 0.19 (how much
   the outputs move when only the sequence of steps changes), warm time.

   Also B3 with graded sources (`source.end_fraction`, docs/model.md §2b); the front's
   convergence ("front"): B3 and its 30/20 deg variant from 25 to 1600 slices, equal
   against end slices holding 1/N^2 of the reservoir, with the measured orders; Tsing
   Shan's energy form at 30 and 400 slices for several blend times tau, and every shipped
   case from 30 to 960 slices with each scheme ("cases"), with the odd-even correction
   ("cases_odd_even"), from 30 to 480 on the blocks with end slices of 1/N^2
   ("cases_graded"), and from 30 to 240 with the scene's step and with Newton steps of the
   implicit step, each run's spread under a relative change of 1e-10 in the basal friction
   beside it ("cases_newton"), and from 30 to 120 on the slices with Newton steps and end
   slices of 1/N^2, with the spread ("cases_graded_newton").

    python benchmarks/schemes.py [--quick] [--parts dam_break,graded,front,tsing_shan,blend,
        cases,cases_graded,cases_odd_even,cases_newton,cases_graded_newton] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, time_call

import jaxflow.scene as jscene
import jaxflow as jf
import jaxflow.verification as jfv

TSING_SHAN = Path(__file__).parent.parent / "cases" / "tsing_shan_1990.toml"
OUTPUTS = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps")
BUDGET = "numerics.max_steps=400000"  # every run below reaches its end within it
CONFIGS = {"slices, energy form": [],
           "slices, momentum form": ["effects.energy_form=false"],
           "blocks, momentum form": ["effects.energy_form=false", "numerics.scheme=blocks"],
           "slices, energy form, odd-even 1": ["numerics.odd_even_damping=1"],
           "slices, energy form, Newton 4": ["numerics.implicit_newton=4"]}
ODD_EVEN_CASES = "slices, energy form, odd-even 1"  # docs/model.md §2c
NEWTON_CASES = "slices, energy form, Newton 4"  # docs/model.md §2 item 6
PERTURBATION = 1e-10  # relative change of the basal friction for `cases_in_slices`' spread


def _simulate(toml: Path, overrides) -> jf.RunoutResult:
    """One run of a scene with `overrides` and the large step `BUDGET`."""
    scene = jscene.load(toml).with_overrides(list(overrides) + [BUDGET])
    return jf.simulate(scene.path(), scene.initial_state(), scene.params(), scene.config())


DAM_BREAK_SCHEMES = {"slices": dict(scheme="slices"),
                     "slices, odd-even 1": dict(odd_even_damping=1.0),  # §2c
                     "slices, extrapolated ends": dict(extrapolated_ends="both"),  # §2 item 2
                     "blocks": dict(scheme="blocks")}


def dam_break(slices, variant=(22.0, 21.0)) -> list[dict]:
    """B3 (or its `variant`, slope and basal friction in degrees) on the slices, the slices
    with the odd-even correction, and the blocks."""
    rows = []
    for scheme, fields in DAM_BREAK_SCHEMES.items():
        cfg = dataclasses.replace(jfv.HYDROSTATIC, **fields, max_steps=150_000)
        for n in slices:
            run = lambda: jfv.b3_dam_break(n, cfg, 0.0, *variant)
            tm = time_call(run, repeats=2)
            rows.append({"variant": "{:g}/{:g}".format(*variant), "scheme": scheme,
                         "n_slices": n, **run(), "time_s": tm["warm_min_s"]})
            print(rows[-1], flush=True)
    return rows


GRADED = ((30, 0.0), (30, 1 / 800), (50, 1 / 3200), (30, 1 / 800), (50, 1 / 800),
          (50, 1 / 3200), (100, 1 / 3200))


def graded_dam_break() -> list[dict]:
    """B3 with graded sources (`source.end_fraction`): slices, then blocks."""
    rows = []
    for scheme, runs in (("slices", GRADED[:3]), ("blocks", ((30, 0.0),) + GRADED[3:])):
        cfg = dataclasses.replace(jfv.HYDROSTATIC, scheme=scheme)
        for n, f in runs:
            rows.append({"scheme": scheme, "n_slices": n, "end_fraction": f,
                         **jfv.b3_dam_break(n, cfg, f)})
            print(rows[-1], flush=True)
    return rows


FRONT_VARIANTS = ((22.0, 21.0), (30.0, 20.0))  # (slope, basal friction) in degrees


def front_convergence(slices) -> list[dict]:
    """B3 (22/21 deg) and the 30/20 deg variant: equal slices against end slices holding
    1/N^2 of the reservoir (docs/model.md §2b), on the blocks and on the slices, with the
    order measured between each resolution and the one before it."""
    rows = []
    for (theta, delta), scheme, grading in itertools.product(
            FRONT_VARIANTS, ("blocks", "slices"), ("equal", "1/N^2")):
        cfg = dataclasses.replace(jfv.HYDROSTATIC, scheme=scheme, max_steps=150_000)
        prev = None
        for n in slices:
            f = 0.0 if grading == "equal" else 1.0 / n**2
            run = lambda: jfv.b3_dam_break(n, cfg, f, theta, delta)
            row = {"variant": f"{theta:g}/{delta:g}", "scheme": scheme, "grading": grading,
                   "n_slices": n}
            try:
                row |= {**run(), "time_s": time_call(run, repeats=2)["warm_min_s"]}
            except ValueError as err:  # the run did not reach 10 s within its step budget
                rows.append(row | {"failed": str(err)})
                print(rows[-1], flush=True)
                continue
            for k in ("L1(5 s)", "front(5 s)", "L1(10 s)", "front(10 s)"):
                row[f"order {k}"] = (math.log(abs(prev[k]) / abs(row[k]), n / prev["n_slices"])
                                     if prev and row[k] and prev[k] else None)
            rows.append(prev := row)
            print(row, flush=True)
    return rows


def tsing_shan(slices, perturb_up_to: int) -> list[dict]:
    """Each configuration at each resolution, with a step budget large enough for every
    run (none may run short), warm-timed; up to `perturb_up_to` slices also at C = 0.19
    instead of 0.2: how much the outputs move when only the sequence of steps changes."""
    rows = []

    def run(overrides):
        scene = jscene.load(TSING_SHAN).with_overrides(overrides + [BUDGET])
        path, s0, params, cfg = (scene.path(), scene.initial_state(), scene.params(),
                                 scene.config())
        f = eqx.filter_jit(lambda p: (lambda r: jnp.stack(
            [r.runout_distance_m, r.final_volume_m3, r.max_front_velocity_mps,
             r.ran_out_of_steps]))(jf.simulate(path, s0, p, cfg)))
        tm = time_call(f, params, repeats=1)
        y = [float(v) for v in f(params)]
        assert not y[3], f"{overrides}: the step budget ran out"
        return y[:3], tm

    for name, overrides in CONFIGS.items():
        for n in slices:
            y, tm = run(overrides + [f"source.n_slices={n}"])
            row = {"config": name, "n_slices": n, **dict(zip(OUTPUTS, y)),
                   "warm_s": tm["warm_min_s"], "compile_s": tm["compile_and_first_s"]}
            if n <= perturb_up_to:
                yp, _ = run(overrides + [f"source.n_slices={n}", "numerics.cfl=0.19"])
                row.update({f"{k}_at_cfl_0.19": v for k, v in zip(OUTPUTS, yp)})
            rows.append(row)
            print(row, flush=True)
        ref = rows[-1]
        for r in rows[-len(slices):]:
            for k in OUTPUTS:
                r[f"{k}_error"] = r[k] / ref[k] - 1
    return rows


def energy_blend(slices=(30, 400), taus=(0.3, 1.0, 3.0, 10.0)) -> list[dict]:
    """Tsing Shan's energy form at each blend time tau (`effects.energy_blend_time_s`) and
    the momentum form, at few and many slices: how much of the answer the blend decides."""
    rows = []
    for n in slices:
        for tau in taus + (None,):
            extra = ["effects.energy_form=false"] if tau is None else [
                f"effects.energy_blend_time_s={tau}"]
            r = _simulate(TSING_SHAN, extra + [f"source.n_slices={n}"])
            rows.append({"n_slices": n, "tau_s": tau, **{
                k: float(getattr(r, k)) for k in OUTPUTS}})
            print(rows[-1], flush=True)
    return rows


CASES = ("tsing_shan_1990", "usgs_flume_2009", "faucon_2003", "fjaerland_2004", "zymoetz_2002",
         "niumian_2008", "yigong_2000")


GRADED_BLOCKS = "blocks, end slices 1/N^2"
GRADED_NEWTON = "slices, energy form, Newton 4, end slices 1/N^2"
GRADED_CONFIGS = {GRADED_BLOCKS: "blocks, momentum form", GRADED_NEWTON: NEWTON_CASES}


def cases_in_slices(slices=(30, 60, 120, 240, 480, 960), warm_up_to: int = 240,
                    configs=("slices, energy form", "blocks, momentum form"),
                    perturbed: bool = False) -> list[dict]:
    """Every shipped case from few to many slices, in each of `configs`: the scene's energy
    form on slices, the blocks (momentum form), or one of `GRADED_CONFIGS` (the blocks, or the
    slices with Newton steps, with end slices of 1/N^2 of the source, docs/model.md §2b):
    each output against the same
    configuration's finest run, the steps, and the time (warm, least of 2, up to
    `warm_up_to` slices; the first call, compilation included, beyond). With `perturbed`,
    each run once more with the basal friction changed by a relative `PERTURBATION`:
    `spread`, the largest relative change of an output (a smooth run's is ~1e-10 times
    its elasticity; a chaotic run's is of order 1)."""
    rows = []
    for case in CASES:
        for name in configs:
            graded = name in GRADED_CONFIGS
            overrides = CONFIGS[GRADED_CONFIGS.get(name, name)]
            first = len(rows)
            for n in slices:
                grading = [f"source.end_fraction={1 / n**2!r}"] if graded else []
                run = lambda n=n, g=grading: _simulate(
                    TSING_SHAN.parent / f"{case}.toml", overrides + g + [f"source.n_slices={n}"])
                t0 = time.perf_counter()
                r = run()
                row = {"case": case, "config": name, "n_slices": n,
                       **{k: float(getattr(r, k)) for k in OUTPUTS},
                       "steps": int(r.steps_taken), "stopped": bool(r.stopped),
                       "duration_s": float(r.duration_s),
                       "ran_out_of_steps": bool(r.ran_out_of_steps),
                       "first_call_s": time.perf_counter() - t0}
                if n <= warm_up_to:
                    row["warm_s"] = time_call(lambda: run().final.x, repeats=2)["warm_min_s"]
                if perturbed:
                    scene = jscene.load(TSING_SHAN.parent / f"{case}.toml")
                    phi = scene.data["basal"]["friction_deg"] * (1 + PERTURBATION)
                    moved = _simulate(TSING_SHAN.parent / f"{case}.toml",
                                      overrides + grading + [f"source.n_slices={n}",
                                                             f"basal.friction_deg={phi!r}"])
                    row["spread"] = max(abs(float(getattr(moved, k)) / row[k] - 1)
                                        for k in OUTPUTS if row[k] != 0)
                rows.append(row)
                print(row, flush=True)
            errors_against_finest(rows[first:])
    return rows


def errors_against_finest(rows) -> None:
    """Each row's outputs against the finest of `rows` that reached its end (`_error`), and
    which run that was (`reference_slices`)."""
    ref = max((r for r in rows if not r["ran_out_of_steps"]), key=lambda r: r["n_slices"])
    for r in rows:
        r["reference_slices"] = ref["n_slices"]
        for k in OUTPUTS:
            r[f"{k}_error"] = r[k] / ref[k] - 1


def _markdown(header: str, rows) -> list[str]:
    """A markdown table: the header's cells, its rule, then one line per row of cells."""
    cells = header.split(" | ")
    return (["| " + header + " |", "|" + "---|" * len(cells)]
            + ["| " + " | ".join(map(str, r)) + " |" for r in rows] + [""])


def table(res) -> str:
    lines = []
    if "dam_break" in res:
        lines += _markdown(
            "variant | scheme | slices | L1 5 s | L1 10 s | front 5 s | front 10 s | "
            "odd-even h (m) | odd-even u (m/s) | steps | warm (s)",
            [(r.get("variant", "22/21"), r["scheme"], r["n_slices"], f"{100 * r['L1(5 s)']:.2f} %",
              f"{100 * r['L1(10 s)']:.2f} %", f"{100 * r['front(5 s)']:+.1f} %",
              f"{100 * r['front(10 s)']:+.1f} %", f"{r['zigzag_h(5 s)']:.4f}",
              f"{r['zigzag_u(5 s)']:.3f}", r["steps"], f"{r['time_s']:.3f}")
             for r in res["dam_break"]])
    if "graded" in res:
        lines += _markdown(
            "scheme | slices | end slice's share | L1 5 s | L1 10 s | front 5 s | front 10 s",
            [(r["scheme"], r["n_slices"],
              f"1/{round(1 / r['end_fraction'])}" if r["end_fraction"] else "equal",
              f"{100 * r['L1(5 s)']:.2f} %", f"{100 * r['L1(10 s)']:.2f} %",
              f"{100 * r['front(5 s)']:+.1f} %", f"{100 * r['front(10 s)']:+.1f} %")
             for r in res["graded"]])
    if "front" in res:
        pct = lambda v, sign="", d=2: "-" if v is None else f"{100 * v:{sign}.{d}f} %"
        order = lambda v: "-" if v is None else f"{v:.2f}"
        lines += _markdown(
            "variant | scheme | end slices | slices | L1 5 s | its floor | uniform floor | "
            "front 5 s | L1 10 s | front 10 s | order L1 5 s | order front 5 s | steps | "
            "warm (s)",
            [(r["variant"], r["scheme"], r["grading"], r["n_slices"], r["failed"])
             if "failed" in r else
             (r["variant"], r["scheme"], r["grading"], r["n_slices"], pct(r["L1(5 s)"]),
              pct(r["floor(5 s)"], d=3), pct(r["uniform floor(5 s)"]), pct(r["front(5 s)"], "+"),
              pct(r["L1(10 s)"]), pct(r["front(10 s)"], "+"), order(r["order L1(5 s)"]),
              order(r["order front(5 s)"]), r["steps"], f"{r['time_s']:.3f}")
             for r in res["front"]])
    if "tsing_shan" in res:
        alt = lambda r, k, f: f"{r[k + '_at_cfl_0.19']:{f}}" if k + "_at_cfl_0.19" in r else "-"
        lines += _markdown(
            "configuration | slices | runout (m) | vs finest | at C = 0.19 | final volume (m3) "
            "| vs finest | at C = 0.19 | max front v (m/s) | warm (s)",
            [(r["config"], r["n_slices"], f"{r['runout_distance_m']:.1f}",
              f"{100 * r['runout_distance_m_error']:+.1f} %", alt(r, "runout_distance_m", ".1f"),
              f"{r['final_volume_m3']:.0f}", f"{100 * r['final_volume_m3_error']:+.1f} %",
              alt(r, "final_volume_m3", ".0f"), f"{r['max_front_velocity_mps']:.2f}",
              f"{r['warm_s']:.2f}") for r in res["tsing_shan"]])
    if "blend" in res:
        lines += _markdown(
            "slices | energy form's tau (s) | runout (m) | final volume (m3) | max front v (m/s)",
            [(r["n_slices"], "momentum form" if r["tau_s"] is None else f"{r['tau_s']:g}",
              f"{r['runout_distance_m']:.1f}", f"{r['final_volume_m3']:.0f}",
              f"{r['max_front_velocity_mps']:.2f}") for r in res["blend"]])
    for part in ("cases", "cases_graded", "cases_odd_even", "cases_newton",
                 "cases_graded_newton"):
        if part not in res:
            continue
        err = lambda r, k: f"{100 * r[k + '_error']:+.1f} %"
        spread = part in ("cases_newton", "cases_graded_newton")
        lines += _markdown(
            "case | configuration | slices | runout (m) | vs reference | final volume (m3) | "
            "vs reference | max front v (m/s) | vs reference | steps | stopped at (s) | time (s)"
            + (" | spread" if spread else ""),
            [(r["case"], r["config"],
              f"{r['n_slices']}" + (" (ran out of steps)" if r["ran_out_of_steps"] else
                                    " (reference)" if r["n_slices"] == r["reference_slices"]
                                    else ""),
              f"{r['runout_distance_m']:.1f}", err(r, "runout_distance_m"),
              f"{r['final_volume_m3']:.4g}", err(r, "final_volume_m3"),
              f"{r['max_front_velocity_mps']:.2f}", err(r, "max_front_velocity_mps"),
              r["steps"], f"{r['duration_s']:.0f}" if r["stopped"] else "not stopped",
              f"{r['warm_s']:.2f}" if "warm_s" in r else f"{r['first_call_s']:.1f} (first)")
             + ((f"{r['spread']:.1e}",) if spread else ())
             for r in res[part]])
    return "\n".join(lines)


PARTS = ("dam_break", "graded", "front", "tsing_shan", "blend", "cases", "cases_graded",
         "cases_odd_even", "cases_newton", "cases_graded_newton")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer resolutions")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    ap.add_argument("--parts", default=",".join(PARTS),
                    help=f"comma-separated: {', '.join(PARTS)} (default: all)")
    a = ap.parse_args()
    parts = a.parts.split(",")
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        ap.error(f"--parts: unknown part(s) {', '.join(unknown)}")
    res = {"machine": machine()}
    if "dam_break" in parts:
        slices = (50, 200) if a.quick else (25, 50, 100, 200, 400, 800, 1600)
        res["dam_break"] = [r for v in FRONT_VARIANTS for r in dam_break(slices, v)]
    if "graded" in parts:
        res["graded"] = graded_dam_break()
    if "front" in parts:
        res["front"] = front_convergence((50, 200) if a.quick else
                                         (25, 50, 100, 200, 400, 800, 1600))
    if "tsing_shan" in parts:
        res["tsing_shan"] = tsing_shan((10, 30) if a.quick else (30, 100, 200, 400, 800),
                                       perturb_up_to=30 if a.quick else 400)
    if "blend" in parts:
        res["blend"] = energy_blend((10, 30) if a.quick else (30, 400))
    if "cases" in parts:
        res["cases"] = cases_in_slices((10, 30) if a.quick else (30, 60, 120, 240, 480, 960))
    if "cases_graded" in parts:
        res["cases_graded"] = cases_in_slices((10, 30) if a.quick else (30, 60, 120, 240, 480),
                                              configs=(GRADED_BLOCKS,))
    if "cases_odd_even" in parts:
        res["cases_odd_even"] = cases_in_slices(
            (10, 30) if a.quick else (30, 60, 120, 240, 480, 960),
            configs=(ODD_EVEN_CASES,))
    if "cases_newton" in parts:  # the scene's scheme and the Newton steps, with spreads
        res["cases_newton"] = cases_in_slices(
            (10, 30) if a.quick else (30, 60, 120, 240), warm_up_to=120,
            configs=("slices, energy form", NEWTON_CASES), perturbed=True)
    if "cases_graded_newton" in parts:  # the slices converged in N, with spreads
        res["cases_graded_newton"] = cases_in_slices(
            (10, 30) if a.quick else (30, 60, 120), warm_up_to=60, configs=(GRADED_NEWTON,),
            perturbed=True)
    if a.out:
        a.out.write_text(json.dumps(res, indent=1))
    print(table(res))


if __name__ == "__main__":
    main()
