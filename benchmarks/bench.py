"""Work-precision benchmarks: what each numerical knob buys and costs.

    jaxflow bench [--quick] [--json] [--out FILE.json] [--markdown FILE.md]
    python benchmarks/bench.py [the same options]

Sections (each a function returning a JSON-able dict; every figure measured in the run):

1. kernel      - t(alpha0) error vs warm time: the first-integral quadrature x nodes,
                 diffrax solvers x tolerances, scipy's solve_ivp looping over alpha0 (what a
                 user would write instead); the rate's error vs alpha0 nodes; the per-run rate
                 table's error vs nodes; compile times.
2. runout      - the compiled step loop vs the plain NumPy port (numpy_baseline.py), and
                 Tsing Shan's runout / final volume / max front velocity vs dt and vs the
                 slice count against time; the cost of each effect switched on and off.
3. gradients   - forward- and reverse-mode gradient time / forward time vs the number of
                 parameters; reverse mode's compiled temporary memory with and without
                 checkpointing.
4. ensembles   - vmapped batches of 1 ... 1000 parameter sets vs sequential runs; the same
                 batch sharded over several (CPU) devices with jax.sharding.

Warm times are the minimum of repeats after a warm-up call (benchmarks/_timing.py). The
Tsing Shan figures use the shipped scene (a reconstructed profile, cases/README.md).
`--quick` uses fewer settings and shorter runs; the headline ratios are measured in both.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _timing import machine, time_alternated, time_call
import numpy_baseline
from runout import tsing_shan_sized

import calibrate as cal
import jaxflow as jf
from jaxflow import _runout
from jaxflow import scene as jscene
from jaxflow._compiled import QUICK_COMPILE, compile_lowered

ROOT = HERE.parent
TSING_SHAN = ROOT / "cases" / "tsing_shan_1990.toml"
DEG = math.pi / 180


# --- 1. the rolling kernel --------------------------------------------------------------
def _kernel_setup():
    """Tsing Shan's bed (d50 50 mm, mean 23 deg, sd 0.1) at 30 (drag, slope) pairs (drag 1.5
    to 30 x T_R(23 deg), slope 5-45 deg) x 24 alpha0 spread over each pair's moving grains:
    the 720 t(alpha0) of one rate evaluation for 30 slices."""
    bed = jf.Bed.from_units(d50_mm=50, particle_density_kgm3=2600, alpha0_mean_deg=23,
                            alpha0_sd_rad=0.1)
    g = bed.grain
    rng = np.random.default_rng(0)
    theta = rng.uniform(5, 45, 30) * DEG
    drag = np.exp(rng.uniform(np.log(1.5), np.log(30), 30)) * np.asarray(
        jf.rolling_threshold(g, theta, 23 * DEG))
    a_min = np.asarray(jf.alpha0_min(g, drag, theta))
    frac = np.linspace(0.02, 0.98, 24)
    alpha0 = a_min[:, None] + frac[None, :] * (np.pi / 2 - theta - a_min)[:, None]
    rep = lambda v: jnp.asarray(np.repeat(v, 24))
    return bed, rep(drag), rep(theta), jnp.asarray(alpha0.ravel())


@eqx.filter_jit
def _t_quad(grain, drag, theta, alpha0, n):
    return jax.vmap(lambda d, t, a: jf.rolling_time(grain, d, t, a, n_nodes=n))(
        drag, theta, alpha0)


@eqx.filter_jit
def _t_ode(grain, drag, theta, alpha0, solver, rtol):
    return jax.vmap(lambda d, t, a: jf.rolling_time(grain, d, t, a, method="ode", solver=solver,
                                                    rtol=rtol, atol=rtol * 1e-2))(
        drag, theta, alpha0)


def _t_scipy(grain, drag, theta, alpha0, rtol, method="DOP853"):
    """What a user would write: solve_ivp per alpha0 with a terminal event."""
    from scipy.integrate import solve_ivp

    c_s, c_c = (np.asarray(c) for c in jf._rolling.rolling_coefficients(grain, drag, theta))
    out = []
    for cs, cc, th, a0 in zip(c_s, c_c, np.asarray(theta), np.asarray(alpha0)):
        a_end = math.pi / 2 - th

        def rhs(t, y, cs=cs, cc=cc):
            return [y[1], cs * math.sin(y[0]) + cc * math.cos(y[0])]

        def arrived(t, y, a_end=a_end):
            return y[0] - a_end

        arrived.terminal, arrived.direction = True, 1
        sol = solve_ivp(rhs, (0.0, 1e3), [a0, 0.0], method=method, events=arrived, rtol=rtol,
                        atol=rtol * 1e-2)
        out.append(sol.t_events[0][0])
    return np.array(out)


def _warm(fn, *args, repeats=5):
    return time_call(fn, *args, repeats=repeats)


def kernel(quick: bool) -> dict:
    """The particle scale: t(alpha0) by the first integral, diffrax and scipy against a
    tight reference (and the cheapest of each at matched accuracy); the rate E against its
    alpha0 nodes and the per-run table."""
    return {**_t_alpha0_paths(quick), **_rate_paths(quick)}


def _t_alpha0_paths(quick: bool) -> dict:
    bed, drag, theta, alpha0 = _kernel_setup()
    g = bed.grain
    ref = np.asarray(_t_ode(g, drag, theta, alpha0, diffrax.Dopri8(), 1e-12))
    err = lambda t: float(np.max(np.abs(np.asarray(t) - ref) / ref))
    out = {"setup": "Tsing Shan bed, 30 (drag, slope) pairs x 24 alpha0 (_kernel_setup); "
                    "reference diffrax Dopri8 rtol 1e-12", "quadrature": [], "diffrax": [], "scipy": []}
    for n in (2, 4, 8) if quick else (2, 3, 4, 6, 8, 16, 32):
        tm = _warm(_t_quad, g, drag, theta, alpha0, n)
        out["quadrature"].append({"n_nodes": n, "error": err(_t_quad(g, drag, theta, alpha0, n)),
                                  **tm})
    solvers = {"Tsit5": diffrax.Tsit5(), "Dopri8": diffrax.Dopri8()}
    if not quick:
        solvers.update({"Dopri5": diffrax.Dopri5(), "Heun": diffrax.Heun()})
    for name, solver in solvers.items():
        for rtol in (1e-4, 1e-8) if quick else (1e-3, 1e-4, 1e-6, 1e-8, 1e-10):
            tm = _warm(_t_ode, g, drag, theta, alpha0, solver, rtol)
            out["diffrax"].append({"solver": name, "rtol": rtol, "error": err(
                _t_ode(g, drag, theta, alpha0, solver, rtol)), **tm})
    for rtol in (1e-6, 1e-9) if quick else (1e-4, 1e-6, 1e-8, 1e-10):
        _t_scipy(g, drag[:2], theta[:2], alpha0[:2], rtol)  # imports, first-call costs
        t0 = time.perf_counter()
        t_sp = _t_scipy(g, drag, theta, alpha0, rtol)
        out["scipy"].append({"method": "DOP853", "rtol": rtol, "error": err(t_sp),
                             "warm_min_s": time.perf_counter() - t0})

    def cheapest(rows, tol):
        ok = [r["warm_min_s"] for r in rows if r["error"] <= tol]
        return min(ok) if ok else None

    out["matched_accuracy"] = {}
    for tol in (1e-4, 1e-7):
        q, d, s = (cheapest(out[k], tol) for k in ("quadrature", "diffrax", "scipy"))
        out["matched_accuracy"][f"{tol:g}"] = {
            "quadrature_s": q, "diffrax_s": d, "scipy_s": s,
            "diffrax_over_quadrature": d / q if q and d else None,
            "scipy_over_quadrature": s / q if q and s else None}
    return out


def _rate_paths(quick: bool) -> dict:
    """The rate E: error vs alpha0 nodes, and the runout's per-run table vs its nodes."""
    bed = _kernel_setup()[0]
    out = {}
    rng = np.random.default_rng(0)
    n_pts = 30
    tau = jnp.asarray(np.exp(rng.uniform(np.log(500.0), np.log(5e4), n_pts)))
    th = jnp.asarray(rng.uniform(5, 45, n_pts) * DEG)
    e_ref = np.asarray(jf.rolling_rate_batch(bed, tau, th, n_alpha=128, n_time=32))
    rel = lambda e: float(np.max(np.abs(np.asarray(e) - e_ref) / np.maximum(e_ref, 1e-300)))
    out["rate_alpha_nodes"] = []
    for na in (4, 8, 24) if quick else (4, 6, 8, 12, 16, 24, 48):
        tm = _warm(lambda *a, na=na: jf.rolling_rate_batch(*a, n_alpha=na, n_time=4), bed, tau, th)
        out["rate_alpha_nodes"].append({"n_alpha": na, "n_time": 4, "error": rel(
            jf.rolling_rate_batch(bed, tau, th, n_alpha=na, n_time=4)), **tm})

    @eqx.filter_jit
    def table_rates(b, tau, th, per_decade, n_slope):
        return jf.RateTable.build(b, jnp.asarray(55 * DEG), per_decade=per_decade,
                                  n_slope=n_slope)(tau, th)

    @eqx.filter_jit
    def table_lookup(table, tau, th):
        return table(tau, th)

    out["rate_table"] = []
    for pd, ns in ((8, 16), (16, 24)) if quick else ((8, 16), (12, 24), (16, 24), (24, 48)):
        tm = _warm(table_rates, bed, tau, th, pd, ns, repeats=3)
        table = jf.RateTable.build(bed, 55 * DEG, per_decade=pd, n_slope=ns)
        look = _warm(table_lookup, table, tau, th)
        out["rate_table"].append({"per_decade": pd, "n_slope": ns, "error": rel(
            table_rates(bed, tau, th, pd, ns)), "build_s": tm["warm_min_s"],
            "lookup_30_s": look["warm_min_s"]})
    direct = _warm(jf.rolling_rate_batch, bed, tau, th)
    out["rate_direct_30_s"] = direct["warm_min_s"]
    return out


# --- 2. the runout ----------------------------------------------------------------------
def numpy_case(t_end: float) -> dict:
    """The NumPy baseline's inputs: a Tsing Shan-sized path (45 -> 10 deg, a 3 m layer from
    the source down, 10 m wide), 355 m^3 in 30 slices, a prescribed 0.05 m/s erosion rate."""
    path, s0 = tsing_shan_sized(erodible_from_m=0.0)
    return dict(x_edges=np.asarray(path.x_edges), z0=np.asarray(path.z0),
                z_rigid=np.asarray(path.z_rigid), width=float(path.width_m),
                x=np.asarray(s0.x), volume=np.asarray(s0.volume), phi_b=30 * DEG, xi=300.0,
                phi=35 * DEG, rho=20e3 / 9.81, bulking=1.2, rate_mps=0.05, t_end=t_end)


def _jaxflow_case(case):
    path = jf.FlowPath(jnp.asarray(case["x_edges"]), jnp.asarray(case["z0"]),
                   jnp.asarray(case["z_rigid"]), jnp.asarray(case["width"]))
    s0 = jf.initial_state(path, case["x"], case["volume"])
    params = jf.RunoutParams(jnp.asarray(case["phi_b"]), jnp.asarray(case["xi"]),
                             jnp.asarray(case["phi"]), jnp.asarray(case["rho"]),
                             jnp.asarray(case["bulking"]),
                             jf.ConstantRate(jnp.asarray(case["rate_mps"])))
    cfg = jf.RunoutConfig(t_end_s=case["t_end"], n_saves=1)
    return path, s0, params, cfg


def run_jaxflow_case(case):
    r = jf.simulate(*_jaxflow_case(case))
    return r.final.x, r.final.u, r.final.volume, r.final.z_bed


def runout_vs_numpy(quick: bool) -> dict:
    case = numpy_case(60.0 if quick else 200.0)
    path, s0, params, cfg = _jaxflow_case(case)
    ours = _warm(jf.simulate, path, s0, params, cfg)
    t0 = time.perf_counter()
    *base, _, n_steps = numpy_baseline.run(**case)
    t_np = time.perf_counter() - t0
    mine = run_jaxflow_case(case)
    diff = max(float(np.max(np.abs(np.asarray(a) - b))) for a, b in zip(mine, base))
    return {"steps": n_steps, "jaxflow_s": ours["warm_min_s"], "jaxflow_compile_s":
            ours["compile_and_first_s"], "numpy_s": t_np, "speedup": t_np / ours["warm_min_s"],
            "max_abs_state_difference": diff}


def _scene(overrides=()):
    s = jscene.load(TSING_SHAN)
    return s.with_overrides(list(overrides)) if overrides else s


def _forward(scene):
    path, s0, params, cfg = scene.path(), scene.initial_state(), scene.params(), scene.config()
    f = eqx.filter_jit(lambda p: _outputs(jf.simulate(path, s0, p, cfg)))
    return f, params


def _outputs(r):
    return jnp.stack([r.runout_distance_m, r.final_volume_m3, r.final.max_front_speed])


def runout(quick: bool) -> dict:
    out = {"vs_numpy": runout_vs_numpy(quick)}
    base = ["numerics.t_end_s=80"] if quick else []  # the mass stops by ~70 s

    def measure(overrides):
        f, p = _forward(_scene(base + list(overrides)))
        tm = _warm(f, p, repeats=2 if quick else 3)
        return np.asarray(f(p)), tm

    names = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps")

    def sweep(key, values):
        rows = [(v, *measure([f"{key}={v}"])) for v in values]
        ref = rows[-1][1]
        return [{key: v, **{n: float(y[i]) for i, n in enumerate(names)},
                 **{f"{n}_error": float(abs(y[i] / ref[i] - 1)) for i, n in enumerate(names)},
                 "warm_s": tm["warm_min_s"], "compile_s": tm["compile_and_first_s"]}
                for v, y, tm in rows]

    out["dt"] = sweep("numerics.cfl", (0.4, 0.2, 0.05) if quick
                      else (0.4, 0.2, 0.1, 0.05, 0.025))
    out["slices"] = sweep("source.n_slices", (10, 30) if quick else (10, 20, 30, 50, 100))
    effects = {"all on (scene)": [], "no entrainment": ["entrainment.law=none"],
               "rate kernel every step (no table)": ["numerics.rate_table=false"],
               "no curvature": ["effects.curvature=false"],
               "momentum form (no energy form)": ["effects.energy_form=false"],
               "coulomb (no turbulence)": ["basal.rheology=coulomb"]}
    if quick:
        for name in ("momentum form (no energy form)", "no curvature", "coulomb (no turbulence)"):
            effects.pop(name)
    out["effects"] = {}
    for name, ov in effects.items():
        y, tm = measure(ov)
        out["effects"][name] = {"warm_s": tm["warm_min_s"], "compile_s": tm["compile_and_first_s"],
                                **{n: float(y[i]) for i, n in enumerate(names)}}
    return out


# --- 2b. the cost of a run: steps, kernels, compilation, the CLI ------------------------
def bare_steps(path, params, cfg, s, n_steps: int):
    """`n_steps` bare steps from the state `s` (no save loop), the state carried as
    `simulate`'s loops carry it (`packed_step`); returns the state."""
    step = lambda c, _: (_runout.packed_step(path, params, cfg, c, s), None)
    return _runout._unpacked(jax.lax.scan(step, _runout._packed(s), None,
                                          length=n_steps)[0], s)


def _step_program(scene, n_steps: int):
    """A scan of `n_steps` bare steps of the scene (`bare_steps`): what one step costs.
    Returns the program and the scene's first state; the program takes and returns
    states."""
    path, s0 = scene.path(), scene.initial_state()
    params = jf.prepare(path, scene.params())
    cfg = scene.config()
    return jax.jit(lambda s: bare_steps(path, params, cfg, s, n_steps)), s0


def _computations(hlo_text: str) -> dict[str, list[str]]:
    """An optimised HLO module's text as {computation name: its instruction lines}."""
    blocks, name = {}, None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if head:
            name = head.group(1)
            blocks[name] = []
        elif name is not None and line.startswith(" "):
            blocks[name].append(line)
    return blocks


def fusions_per_iteration(hlo_text: str) -> int:
    """The fusions one iteration of the program's loop runs: those of the loop's body and
    of the loops inside it, and of a conditional's first branch only (`step_fusions`
    counts every branch; in the step, the erosion bookkeeping's window switch holds a copy
    per window size, and its first, the smallest window, runs while the mass fits in it)."""
    blocks = _computations(hlo_text)

    def run(name):
        n = 0
        for line in blocks.get(name, []):
            n += " fusion(" in line
            branches = re.search(r"branch_computations=\{%?([\w.\-]+)", line)
            if branches:
                n += run(branches.group(1))
            if " while(" in line:
                n += sum(run(re.search(k + r"=%?([\w.\-]+)", line).group(1))
                         for k in ("condition", "body"))
        return n

    loops = [line for lines in blocks.values() for line in lines if " while(" in line]
    body = re.search(r"body=%?([\w.\-]+)", loops[0]).group(1)  # the outermost loop's
    return run(body)


def _cli_seconds(args, env_extra) -> float:
    env = {**os.environ, **env_extra}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "jaxflow.cli", *args], check=True, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    return time.perf_counter() - t0


def speed(quick: bool) -> dict:
    """Tsing Shan as shipped (200 s simulated): warm forward time, steps, dt / dt_CFL; the
    compiled step's kernels (XLA fusions) and cost; compile times; the CLI's `run` in a
    fresh process with an empty and with a warm compilation cache; the README main job."""
    import tempfile

    scene = _scene()
    path, s0, params, cfg = scene.path(), scene.initial_state(), scene.params(), scene.config()
    sim = jax.jit(lambda p: jf.simulate(path, s0, p, cfg))
    t0 = time.perf_counter()
    compiled = sim.lower(params).compile()
    compile_s = time.perf_counter() - t0
    tm = time_call(compiled, params, repeats=7)  # ~0.1 s each: the least of 7 is steadier
    r = compiled(params)
    # the same program compiled as `jaxflow run` and `calibrate` compile theirs
    t0 = time.perf_counter()
    quick = compile_lowered(sim.lower(params), QUICK_COMPILE)
    compile_quick_s = time.perf_counter() - t0
    quick_tm = time_call(quick, params, repeats=7)
    step_f, st = _step_program(scene, 500)
    text = step_f.lower(st).compile().as_text()
    moving = step_f(step_f(st))  # ~50 s into the run: every effect active
    step_tm = time_call(step_f, moving, repeats=3)
    grad = jax.jit(jax.grad(lambda p: jf.simulate(path, s0, p, cfg).runout_distance_m))
    t0 = time.perf_counter()
    grad.lower(params).compile()
    grad_compile_s = time.perf_counter() - t0
    out = {"tsing_shan_forward_warm_s": tm["warm_min_s"], "tsing_shan_steps": int(r.steps_taken),
           "cfl_efficiency": float(r.cfl_efficiency), "cfl": cfg.cfl,
           "step_fusions": text.count(" fusion("), "step_fusions_run": fusions_per_iteration(text),
           "step_custom_calls": text.count("custom-call("),
           "step_us": step_tm["warm_min_s"] / 500 * 1e6, "compile_s": compile_s,
           "compile_quick_s": compile_quick_s,
           "tsing_shan_forward_quick_warm_s": quick_tm["warm_min_s"],
           "gradient_compile_s": grad_compile_s}
    case = str(TSING_SHAN)
    with tempfile.TemporaryDirectory() as tmp:
        cache = {"JAXFLOW_CACHE_DIR": os.path.join(tmp, "cache")}
        run = ["run", case, "--out", os.path.join(tmp, "run")]
        out["run_cli_fresh_s"] = _cli_seconds(run, cache)
        out["run_cli_cached_s"] = _cli_seconds(run, cache)
        if not quick or os.environ.get("JAXFLOW_BENCH_MAIN_JOB", "1") != "0":
            out["main_job_s"] = _cli_seconds(["calibrate", case, "--out",
                                              os.path.join(tmp, "cal")],
                                             {"JAXFLOW_CACHE_DIR": os.path.join(tmp, "cache2")})
    return out


# --- 3. gradients -----------------------------------------------------------------------
def gradients(quick: bool) -> dict:
    scene = _scene(["numerics.t_end_s=80"] if quick else [])
    path, s0, params, cfg = scene.path(), scene.initial_state(), scene.params(), scene.config()
    keys = ("basal.friction_deg", "basal.turbulence_ms2", "entrainment.alpha0_mean_deg")

    def with_theta(theta):  # the first len(theta) keys; the others keep the scene's values
        p = params
        for k, v in zip(keys, theta):  # model units (rad, m/s^2): the setters' where only
            p = eqx.tree_at(cal.SETTERS[k][0], p, v)
        return p

    theta0 = jnp.array([float(params.basal_friction_rad), float(params.turbulence_ms2),
                        float(params.law.bed.alpha0.mean_rad)])

    def misfit(theta, config=cfg):
        y = _outputs(jf.simulate(path, s0, with_theta(theta), config))
        return jnp.sum((y / jax.lax.stop_gradient(y) - 1.01) ** 2)

    # The forward run and every gradient alternated round by round (`time_alternated`), so
    # that a ratio's two halves are timed at the same moments: this VM's speed drifts by up
    # to 2x within minutes. theta0[:n] alone: concatenated with the others,
    # their zero tangents would still be carried (a tangent is the whole array's), the rate
    # table's with them.
    counts = (1, 3) if quick else (1, 2, 3)
    calls = {"forward": (jax.jit(misfit), (theta0,))}
    for n in counts:
        calls[f"forward mode {n}"] = (jax.jit(jax.jacfwd(misfit)), (theta0[:n],))
        calls[f"reverse mode {n}"] = (jax.jit(jax.grad(misfit)), (theta0[:n],))
    rounds = 7
    tm = time_alternated(calls, rounds=rounds)
    fwd = tm["forward"]["warm_min_s"]
    out = {"forward_s": fwd, "rounds": rounds, "rows": []}
    for n in counts:
        jf_, rev = tm[f"forward mode {n}"]["warm_min_s"], tm[f"reverse mode {n}"]["warm_min_s"]
        out["rows"].append({"n_parameters": n, "forward_mode_s": jf_, "reverse_mode_s": rev,
                            "forward_mode_over_forward": jf_ / fwd,
                            "reverse_mode_over_forward": rev / fwd})
    # Reverse mode's memory: XLA's compiled temporary buffers, with and without checkpoint.
    out["reverse_temp_bytes"] = {}
    for ck in (True, False):
        c = dataclasses.replace(cfg, checkpoint=ck)
        comp = jax.jit(jax.grad(lambda t, c=c: misfit(t, c))).lower(theta0).compile()
        mem = comp.memory_analysis()
        out["reverse_temp_bytes"]["checkpoint" if ck else "no checkpoint"] = (
            int(mem.temp_size_in_bytes) if mem is not None else None)
    return out


# --- 4. ensembles -----------------------------------------------------------------------
ENSEMBLE_SCENE = ["numerics.t_end_s=40", "source.n_slices=10", "entrainment.law=none"]


def _ensemble_fn():
    scene = _scene(ENSEMBLE_SCENE)
    path, s0, params, cfg = scene.path(), scene.initial_state(), scene.params(), scene.config()
    # Under vmap every step of the budget is computed (the skips become selects): a budget
    # of 1.5x the steps one member takes, plus a group per save.
    steps = int(jf.simulate(path, s0, params, cfg).steps_taken)
    cfg = dataclasses.replace(cfg, max_steps=int(1.5 * steps) + 8 * cfg.n_saves)

    def one(phi):
        r = jf.simulate(path, s0, eqx.tree_at(lambda a: a.basal_friction_rad, params, phi), cfg)
        return r.runout_distance_m

    return one


def ensembles(quick: bool) -> dict:
    one = _ensemble_fn()
    single = jax.jit(one)
    batched = jax.jit(jax.vmap(one))
    phis = jnp.asarray(np.linspace(28, 34, 1000) * DEG)
    n_seq = 10 if quick else 50
    jax.block_until_ready(single(phis[0]))
    t0 = time.perf_counter()
    for i in range(n_seq):
        jax.block_until_ready(single(phis[i]))
    seq_rate = n_seq / (time.perf_counter() - t0)
    rows = []
    for b in (1, 10, 100, 1000):
        tm = _warm(batched, phis[:b], repeats=2)
        rows.append({"members": b, "warm_s": tm["warm_min_s"], "members_per_s":
                     b / tm["warm_min_s"], "gain_over_sequential": b / tm["warm_min_s"] / seq_rate})
    sharded = _sharded_subprocess()
    return {"scene": "Tsing Shan, 10 slices, 40 s, no entrainment (basal friction varied)",
            "sequential_members_per_s": seq_rate, "vmapped": rows, "sharded": sharded}


def _sharded_subprocess(devices: int = 2) -> dict:
    """The 1000-member batch sharded over `devices` CPU devices, in a fresh process (the
    device count is fixed when jax starts)."""
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
    r = subprocess.run([sys.executable, str(HERE / "bench.py"), "--sharded-child"], env=env,
                       check=False, capture_output=True, text=True)
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def sharded_child() -> dict:
    """Runs in the child: one vmapped program, its batch axis sharded over every device.
    The same code runs unchanged on several GPUs (jax.devices() are then GPUs)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devs = jax.devices()
    mesh = Mesh(np.array(devs), ("members",))
    shard = NamedSharding(mesh, PartitionSpec("members"))
    one = _ensemble_fn()
    phis = jax.device_put(jnp.asarray(np.linspace(28, 34, 1000) * DEG), shard)
    f = jax.jit(jax.vmap(one), in_shardings=shard, out_shardings=shard)
    tm = time_call(f, phis, repeats=2)
    plain = jax.jit(jax.vmap(one))(jnp.asarray(np.linspace(28, 34, 1000) * DEG))
    same = float(jnp.max(jnp.abs(f(phis) - plain)))
    return {"devices": len(devs), "device_kind": devs[0].device_kind, "members": 1000,
            "warm_s": tm["warm_min_s"], "members_per_s": 1000 / tm["warm_min_s"],
            "max_abs_difference_vs_unsharded": same}


# --- report -----------------------------------------------------------------------------
def headline(res: dict) -> dict:
    k = res["kernel"]["matched_accuracy"]["1e-07"]
    g = res["gradients"]["rows"]
    three = [r for r in g if r["n_parameters"] == 3][0]
    mode = ("forward" if three["forward_mode_over_forward"] <= three["reverse_mode_over_forward"]
            else "reverse")
    big = [r for r in res["ensembles"]["vmapped"] if r["members"] == 1000][0]
    scene_fwd = res["runout"]["effects"]["all on (scene)"]["warm_s"]
    return {
        "first_integral_vs_diffrax_speedup": k["diffrax_over_quadrature"],
        "first_integral_vs_scipy_speedup": k["scipy_over_quadrature"],
        "matched_accuracy_t_alpha0": 1e-7,
        "runout_vs_numpy_speedup": res["runout"]["vs_numpy"]["speedup"],
        "gradient_over_forward": min(three["forward_mode_over_forward"],
                                     three["reverse_mode_over_forward"]),
        "gradient_mode": mode,
        "ensemble_throughput_gain": big["gain_over_sequential"],
        "tsing_shan_forward_80s_warm_s" if res["quick"] else "tsing_shan_forward_200s_warm_s":
            scene_fwd,
        **{k: res["speed"][k] for k in (
            "tsing_shan_forward_warm_s", "tsing_shan_steps", "cfl_efficiency", "step_fusions",
            "step_fusions_run", "step_us", "compile_s", "compile_quick_s", "run_cli_fresh_s",
            "run_cli_cached_s", "main_job_s")
           if k in res["speed"]},
    }


def markdown(res: dict) -> str:
    m, h = res["machine"], res["headline"]
    lines = [f"Measured {m['date']} on {m['device']} ({m['cpu_count']} cores), Python "
             f"{m['python']}, jax {m['jax']}, float64, {'quick' if res['quick'] else 'full'} "
             "mode.", "", "| headline | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |"
              for k, v in h.items()]
    lines += (_kernel_tables(res["kernel"]) + _runout_tables(res["runout"])
              + _gradient_tables(res["gradients"]) + _ensemble_tables(res["ensembles"]))
    return "\n".join(lines) + "\n"


def _kernel_tables(k: dict) -> list[str]:
    lines = []
    lines += ["", "**t(alpha0)**, max relative error over 720 (drag, slope, alpha0) vs warm time of the batch:",
              "", "| path | setting | error | warm (ms) | compile (s) |", "|---|---|---|---|---|"]
    for r in k["quadrature"]:
        lines.append(f"| first integral | {r['n_nodes']} nodes | {r['error']:.1e} | "
                     f"{r['warm_min_s'] * 1e3:.3f} | {r['compile_and_first_s']:.2f} |")
    for r in k["diffrax"]:
        lines.append(f"| diffrax {r['solver']} | rtol {r['rtol']:g} | {r['error']:.1e} | "
                     f"{r['warm_min_s'] * 1e3:.3f} | {r['compile_and_first_s']:.2f} |")
    for r in k["scipy"]:
        lines.append(f"| scipy solve_ivp {r['method']} loop | rtol {r['rtol']:g} | "
                     f"{r['error']:.1e} | {r['warm_min_s'] * 1e3:.3f} | - |")
    lines += ["", "**Rate E** at 30 (tau, theta), max relative error vs the alpha0 nodes "
              "(n_time 4) and vs the per-run table:", "",
              "| setting | error | warm (ms) |", "|---|---|---|"]
    for r in k["rate_alpha_nodes"]:
        lines.append(f"| kernel, n_alpha {r['n_alpha']} | {r['error']:.1e} | "
                     f"{r['warm_min_s'] * 1e3:.3f} |")
    for r in k["rate_table"]:
        lines.append(f"| table {r['per_decade']}/decade x {r['n_slope']} slopes (build; lookup)"
                     f" | {r['error']:.1e} | {r['build_s'] * 1e3:.1f}; "
                     f"{r['lookup_30_s'] * 1e3:.3f} |")
    return lines


def _runout_tables(ro: dict) -> list[str]:
    lines = []
    v = ro["vs_numpy"]
    lines += ["", f"**Step loop vs NumPy** ({v['steps']} steps, 30 slices, prescribed erosion): "
              f"jaxflow {v['jaxflow_s'] * 1e3:.1f} ms, NumPy {v['numpy_s'] * 1e3:.0f} ms "
              f"({v['speedup']:.1f}x); final states differ by {v['max_abs_state_difference']:.1e}."]
    for key, label in (("dt", "numerics.cfl"), ("slices", "source.n_slices")):
        lines += ["", f"**Tsing Shan vs {label}** (errors relative to the finest setting):", "",
                  f"| {label} | runout (m) | err | final volume (m3) | err | max front v (m/s) "
                  "| err | warm (s) |", "|---|---|---|---|---|---|---|---|"]
        for r in ro[key]:
            lines.append(f"| {r[label]} | {r['runout_distance_m']:.2f} | "
                         f"{r['runout_distance_m_error']:.1e} | {r['final_volume_m3']:.0f} | "
                         f"{r['final_volume_m3_error']:.1e} | {r['max_front_velocity_mps']:.3f} "
                         f"| {r['max_front_velocity_mps_error']:.1e} | {r['warm_s']:.2f} |")
    lines += ["", "**Cost of each effect** (Tsing Shan):", "",
              "| run | warm (s) | compile (s) | runout (m) | final volume (m3) |",
              "|---|---|---|---|---|"]
    for name, r in ro["effects"].items():
        lines.append(f"| {name} | {r['warm_s']:.2f} | {r['compile_s']:.1f} | "
                     f"{r['runout_distance_m']:.1f} | {r['final_volume_m3']:.0f} |")
    return lines


def _gradient_tables(g: dict) -> list[str]:
    lines = []
    lines += ["", f"**Gradients** (Tsing Shan misfit; forward run {g['forward_s']:.2f} s):", "",
              "| parameters | forward mode / forward | reverse mode / forward |", "|---|---|---|"]
    for r in g["rows"]:
        lines.append(f"| {r['n_parameters']} | {r['forward_mode_over_forward']:.2f} | "
                     f"{r['reverse_mode_over_forward']:.2f} |")
    mem = g["reverse_temp_bytes"]
    lines += ["", "Reverse mode's compiled temporary memory: " + ", ".join(
        f"{k} {v / 2**20:.1f} MiB" if v is not None else f"{k} n/a" for k, v in mem.items())]
    return lines


def _ensemble_tables(e: dict) -> list[str]:
    lines = []
    lines += ["", f"**Ensembles** ({e['scene']}); sequential "
              f"{e['sequential_members_per_s']:.1f} members/s:", "",
              "| members | warm (s) | members/s | gain |", "|---|---|---|---|"]
    for r in e["vmapped"]:
        lines.append(f"| {r['members']} | {r['warm_s']:.3f} | {r['members_per_s']:.1f} | "
                     f"{r['gain_over_sequential']:.1f} |")
    sh = e["sharded"]
    if "error" in sh:
        lines.append(f"\nSharded: failed ({sh['error']}).")
    else:
        lines.append(f"\nSharded over {sh['devices']} {sh['device_kind']} devices: 1000 members "
                     f"in {sh['warm_s']:.3f} s ({sh['members_per_s']:.1f} members/s), results "
                     f"equal to the unsharded batch to {sh['max_abs_difference_vs_unsharded']:.1e}.")
    return lines


def _sections() -> dict:
    return {"speed": speed, "kernel": kernel, "runout": runout, "gradients": gradients,
            "ensembles": ensembles}


def run_all(quick: bool, log=lambda s: None) -> dict:
    res = {"machine": machine(), "quick": quick}
    for name, fn in _sections().items():
        t0 = time.perf_counter()
        log(f"bench: {name} ...")
        res[name] = fn(quick)
        res[name]["section_s"] = time.perf_counter() - t0
        log(f"bench: {name} done in {res[name]['section_s']:.0f} s")
    res["headline"] = headline(res)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="jaxflow bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer settings, shorter runs")
    ap.add_argument("--json", action="store_true", help="print one JSON object (the headline "
                    "figures and every section) on stdout")
    ap.add_argument("--out", default=None, help="also write the full results to this JSON file")
    ap.add_argument("--markdown", default=None, help="also write the tables to this file")
    ap.add_argument("--section", choices=tuple(_sections()), default=None,
                    help="run this section alone and print its JSON (no headline)")
    ap.add_argument("--sharded-child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.sharded_child:
        print(json.dumps(sharded_child()))
        return 0
    log = lambda s: print(s, file=sys.stderr, flush=True)
    if a.section:
        res = {"machine": machine(), "quick": a.quick, a.section: _sections()[a.section](a.quick)}
        if a.out:
            Path(a.out).write_text(json.dumps(res, indent=2))
        print(json.dumps(res))
        return 0
    res = run_all(a.quick, log)
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2))
    if a.markdown:
        Path(a.markdown).write_text(markdown(res))
    if a.json:
        print(json.dumps({**res["headline"], "sections": res}))
    else:
        print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
