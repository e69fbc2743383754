"""The `jaxflow` command line. Each verb validates its input and exits non-zero with a
one-line message (never a traceback) on bad input."""

from __future__ import annotations

import argparse
import json
import math
import sys


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


# the commands whose --out (and --markdown) name a file; the others' --out is a folder
_FILE_OUTPUTS = ("profile", "bench")


def _check_writable(option: str, value: str, folder: bool) -> None:
    """Refuse, before anything runs, an output path that cannot be written: one that is a
    file where a folder is wanted (or the other way round), one below a file, or one whose
    nearest existing folder refuses a new entry (the outputs are written into a temporary
    sibling first: `outputs.AtomicDir`, `_cmd_profile`). The probe leaves nothing behind."""
    import os
    import tempfile
    from pathlib import Path

    target = Path(value)
    if target.exists() and target.is_dir() != folder:
        kind = "is not a folder" if folder else "is a folder"
        raise UserError(f"{option} {value}: exists and {kind}")
    base = target.resolve().parent
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        raise UserError(f"{option} {value}: {base} is a file, not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".jaxflow-probe.", dir=base))
    except OSError as err:
        raise UserError(f"{option} {value}: cannot write in {base} ({err.strerror})") from None


def _check_outputs(args) -> None:
    for option in ("out", "markdown"):
        value = getattr(args, option, None)
        if value is not None:
            folder = option == "out" and args.command not in _FILE_OUTPUTS
            _check_writable(f"--{option}", value, folder)


def _rate_parser(sub) -> None:
    p = sub.add_parser(
        "rate",
        help="progressive-scouring entrainment rate for one drag and slope",
        description="Entrainment rate by progressive scouring (thesis Ch. 3, App. A).",
    )
    p.add_argument("--d50-mm", type=float, required=True, help="median grain size (mm)")
    p.add_argument("--particle-density", type=float, required=True,
                   help="grain solid density (kg/m^3)")
    p.add_argument("--slope-deg", type=float, required=True, help="bed slope (deg), [0, 90)")
    drag = p.add_mutually_exclusive_group(required=True)
    drag.add_argument("--shear-stress-pa", type=float, help="basal shear stress (Pa)")
    drag.add_argument("--drag-force-n", type=float, help="drag on one grain, per m of rod (N)")
    p.add_argument("--alpha0-mean-deg", type=float, required=True,
                   help="mean resting angle alpha0 (deg)")
    p.add_argument("--alpha0-sd-rad", type=float, default=0.1,
                   help="sd of alpha0 (rad; the thesis's 0.1 is radians). Default 0.1")
    p.add_argument("--pdf", choices=("normal", "uniform"), default="normal")
    p.add_argument("--contact-friction", type=float, default=None,
                   help="grain contact friction coefficient; absent: pure rolling")
    p.add_argument("--inertia", choices=("thesis", "disk"), default="thesis")
    p.add_argument("--grain-radius", choices=("half_d50", "d50"), default="half_d50",
                   help="grain radius R: d50/2 (Ch. 3, App. A; default) or d50 (Ch. 6, 7)")
    p.add_argument("--method", choices=("quadrature", "ode"), default="quadrature")
    p.add_argument("--flow-height-m", type=float, default=None,
                   help="flow height, for the shear threshold [3-2] (optional)")
    p.add_argument("--flow-density", type=float, default=None,
                   help="flow bulk density (kg/m^3), for [3-2] (default: particle density)")
    p.add_argument("--bed-friction-deg", type=float, default=None,
                   help="bed internal friction angle, for [3-2] (optional)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_rate)


def _rate_bed(args):
    """The bed of `jaxflow rate`'s flags; a bad value's error names its flag."""
    from ._rate import Bed

    flags = {"d50_mm": "--d50-mm", "particle_density_kgm3": "--particle-density",
             "alpha0_mean_deg": "--alpha0-mean-deg", "alpha0_sd_rad": "--alpha0-sd-rad",
             "contact_friction": "--contact-friction"}
    try:
        return Bed.from_units(
            d50_mm=args.d50_mm, particle_density_kgm3=args.particle_density,
            alpha0_mean_deg=args.alpha0_mean_deg, alpha0_sd_rad=args.alpha0_sd_rad,
            pdf=args.pdf, contact_friction=args.contact_friction, inertia=args.inertia,
            grain_radius=args.grain_radius)
    except ValueError as err:  # name the flag, not the keyword argument
        name = str(err).split(" ", 1)[0]
        raise UserError(str(err).replace(name, flags.get(name, name), 1)) from None


def _rate_load(args, radius_m: float) -> tuple[float, float]:
    """(shear stress (Pa), drag on one grain (N)) from whichever of the two was given."""
    from . import _validate as check
    from ._grain import drag_from_stress, stress_from_drag

    if args.shear_stress_pa is not None:
        check.nonnegative("--shear-stress-pa", args.shear_stress_pa)
        return args.shear_stress_pa, float(drag_from_stress(args.shear_stress_pa, radius_m))
    check.nonnegative("--drag-force-n", args.drag_force_n)
    return float(stress_from_drag(args.drag_force_n, radius_m)), args.drag_force_n


def _rate_shear_threshold(args, bed, theta: float) -> float | None:
    """T_s of eq. [3-2] where --flow-height-m and --bed-friction-deg are given, else None."""
    from . import _validate as check
    from ._grain import shear_threshold

    if args.flow_height_m is None and args.bed_friction_deg is None:
        return None
    if args.flow_height_m is None or args.bed_friction_deg is None:
        raise UserError("--flow-height-m and --bed-friction-deg go together (eq. [3-2])")
    check.nonnegative("--flow-height-m", args.flow_height_m)
    check.in_range("--bed-friction-deg", args.bed_friction_deg, 0.0, 90.0, hi_open=True)
    rho_f = args.flow_density if args.flow_density is not None else args.particle_density
    check.positive("--flow-density", rho_f)
    return float(shear_threshold(bed.grain, theta, args.flow_height_m, rho_f,
                                 math.radians(args.bed_friction_deg)))


def _print_rate(out: dict, contact_friction) -> None:
    print(f"entrainment rate      {out['rate_mps']:.6g} m/s   ({out['method']}, {out['pdf']} "
          f"alpha0 PDF, {out['inertia']} inertia)")
    print(f"drag on one grain     {out['drag_force_n']:.6g} N  (shear stress "
          f"{out['shear_stress_pa']:.6g} Pa on 2R x 1 m)")
    print(f"alpha0_min            {out['alpha0_min_deg']:.4f} deg; mobile fraction of the bed "
          f"{out['mobile_fraction']:.4g}")
    print(f"T_R at mean alpha0    {out['rolling_threshold_at_mean_n']:.6g} N  [3-1]")
    if out["shear_threshold_n"] is not None:
        print(f"T_s (shear failure)   {out['shear_threshold_n']:.6g} N  [3-2]")
    print(f"erosion mode          {out['mode']}  (§3.4.2.1, vs T_R at the mean alpha0)")
    if contact_friction is not None:
        slip = out["slip_onset_deg"]
        print("slip onset            " + (f"{slip:.4f} deg" if slip is not None else
                                          "none: the grain rolls all the way"))


def _cmd_rate(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    from . import _validate as check
    from ._grain import MODES, alpha0_min, erosion_mode, rolling_threshold, slip_onset_angle
    from ._rate import rolling_rate

    bed = _rate_bed(args)
    check.in_range("--slope-deg", args.slope_deg, 0.0, 90.0, hi_open=True, unit="deg")
    theta = math.radians(args.slope_deg)
    bed.check_slope(theta, "--slope-deg")
    tau, drag = _rate_load(args, bed.grain.radius_m)
    t_s = _rate_shear_threshold(args, bed, theta)
    a_min = float(alpha0_min(bed.grain, drag, theta))
    t_r_mean = float(rolling_threshold(bed.grain, theta, bed.alpha0.mean_rad))
    a_s = float(slip_onset_angle(bed.grain, drag, theta))
    slips = bed.grain.contact_friction is not None and a_s < math.pi / 2 - theta
    out = {
        "rate_mps": float(rolling_rate(bed, drag, theta, method=args.method)),
        "drag_force_n": drag,
        "shear_stress_pa": tau,
        "alpha0_min_deg": math.degrees(a_min),
        "mobile_fraction": 1.0 - float(bed.alpha0.cdf(a_min, theta)) if drag > 0 else 0.0,
        "rolling_threshold_at_mean_n": t_r_mean,
        "shear_threshold_n": t_s,
        "mode": MODES[int(erosion_mode(drag, t_r_mean, t_s))],
        "slip_onset_deg": math.degrees(a_s) if slips else None,
        "method": args.method,
        "inertia": args.inertia,
        "pdf": args.pdf,
        "slope_deg": args.slope_deg,
        "d50_mm": args.d50_mm,
        "grain_radius": args.grain_radius,
    }
    if args.json:
        print(json.dumps(out))
    else:
        _print_rate(out, bed.grain.contact_friction)
    return 0


def _bar(label: str, fraction: float, extra: str = "", done: bool = False) -> None:
    n = int(30 * fraction)
    sys.stderr.write(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {100 * fraction:3.0f}%  {extra}")
    if done or fraction >= 1:
        sys.stderr.write("\n")
    sys.stderr.flush()


def _progress(label: str):
    """A one-line progress bar of a run on stderr when it is a terminal (silent otherwise)."""
    if not sys.stderr.isatty():
        return None
    return lambda fraction, state: _bar(label, fraction, f"t = {float(state.t):7.1f} s",
                                        bool(state.stopped))


def _count_progress(label: str, what: str):
    """A running count with the elapsed time, for work of unknown length (silent off a
    terminal)."""
    import time

    if not sys.stderr.isatty():
        return None
    t0 = time.perf_counter()

    def show(n):
        sys.stderr.write(f"\r{label}: {n} {what}, {time.perf_counter() - t0:6.0f} s")
        sys.stderr.flush()

    return show


def _fraction_progress(label: str, total: int | None = None, unit: str = ""):
    """A progress bar of `fraction` done, with the elapsed time, and with `total` items the
    rate in `unit`/s (silent off a terminal)."""
    import time

    if not sys.stderr.isatty():
        return None
    t0 = time.perf_counter()
    first = {}  # time and fraction of the first report: the rate leaves the compile out

    def show(fraction):
        now = time.perf_counter()
        t1, f1 = first.setdefault("at", (now, fraction))
        rate = ""
        if total and now > t1:
            rate = f", {(fraction - f1) * total / (now - t1):.2f} {unit}/s"
        _bar(label, fraction, f"{now - t0:6.0f} s{rate}")

    return show


def _run_scene(scene, label: str, store):
    """The scene's run with the peaks `profile.csv` needs, its programs kept in `store`
    (None: compiled in this process only), and its wall time."""
    import dataclasses
    import time

    from ._runout import simulate_chunked, simulate_chunked_ahead

    config = dataclasses.replace(scene.config(), track_peaks=True)  # for profile.csv
    t0 = time.perf_counter()
    ahead = None if store is None else scene.inputs_ahead(prepared=True, store=store)
    if ahead is not None:  # a new scene: its two programs compile side by side
        simulate_chunked_ahead(*ahead, config, n_chunks=20, store=store)
    path, state0, params = scene.inputs(prepared=True, store=store)
    result = simulate_chunked(path, state0, params, config, n_chunks=20,
                              callback=_progress(label), store=store)
    return result, time.perf_counter() - t0


def _kept_programs():
    """The store of a command that runs a scene once or twice (`run`, `compare`), and the
    block within which its outputs' programs are kept there too (`programs_kept_in`)."""
    from ._compiled import programs_kept_in

    return programs_kept_in(_executable_store(quick_compile=True))


def compilation_cache_dir() -> str | None:
    """Where the CLI keeps JAX's persistent compilation cache: $JAXFLOW_CACHE_DIR, else
    $XDG_CACHE_HOME/jaxflow (~/.cache/jaxflow); JAXFLOW_CACHE_DIR=off turns it off."""
    import os

    chosen = os.environ.get("JAXFLOW_CACHE_DIR")
    if chosen is not None:
        return None if chosen.strip().lower() in ("", "off", "0", "none") else chosen
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxflow")


def _executable_store(quick_compile: bool):
    """The command's compiled programs, kept beside the compilation cache
    (`ExecutableStore`: a second run of the same scene neither traces nor compiles them);
    None when the cache is off. `quick_compile`: for a command whose programs cost more to
    compile than to call (`jaxflow run`, `calibrate`), not for one that calls them
    thousands of times (`posterior`, `ensemble`)."""
    import os

    from ._compiled import ExecutableStore

    cache = compilation_cache_dir()
    return None if cache is None else ExecutableStore(os.path.join(cache, "executables"),
                                                     quick_compile)


def _setup_jax() -> None:
    """float64, and the persistent compilation cache: a second run of the same scene shape
    loads its compiled programs instead of compiling them again."""
    import jax

    jax.config.update("jax_enable_x64", True)
    cache = compilation_cache_dir()
    if cache is not None:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _load_scene(args):
    _setup_jax()
    from . import scene as sc

    try:
        scene = sc.load(args.scene)
        if args.set:
            scene = scene.with_overrides(args.set)
        if getattr(args, "no_entrainment", False):
            scene = scene.without_entrainment()
        return scene
    except sc.SceneError as err:
        raise UserError(str(err)) from None


def _print_warnings(warnings) -> None:
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)


def _figure_workers(figures: bool):
    """Processes that draw the figures on the other cores (`_drawing.Workers`), started
    before the run so that they have imported Matplotlib by its end; none on one core."""
    from ._cores import available_cores
    from ._drawing import Workers

    cores = available_cores()
    return Workers(min(2, cores) if figures and cores > 1 else 0)


def _cmd_run(args) -> int:
    with _figure_workers(not args.no_figures) as workers:  # before JAX is imported
        from . import outputs
        from .scene import dumps

        scene = _load_scene(args)
        with _kept_programs() as store:
            result, wall = _run_scene(scene, scene.data["scene"]["name"] or "run", store)
            summ = outputs.summary(scene, result, wall)
            # (the workers end before a failure's temporary folder is removed)
            with outputs.AtomicDir(args.out) as tmp, workers:
                if not args.no_figures:  # drawn while the files below are written
                    workers.send(outputs.figure_data(scene, result,
                                                     observations=summ["observations"]), tmp)
                outputs.write_json(summ, tmp / "summary.json")
                outputs.write_timeseries(result, tmp / "timeseries.csv")
                outputs.write_profile(result, tmp / "profile.csv")
                outputs.write_states(result, tmp / "states.npz")
                (tmp / "scene_used.toml").write_text(dumps(scene))
                if not args.no_figures:
                    workers.finish()
    print(f"runout {summ['runout_distance_m']:.1f} m, max front velocity "
          f"{summ['max_front_velocity_mps']:.2f} m/s, volume {summ['initial_volume_m3']:.4g} -> "
          f"{summ['final_volume_m3']:.4g} m^3, stopped: {summ['stopped']} "
          f"(t = {summ['duration_s']:.1f} s), mass balance {summ['mass_balance_error']:.1e}, "
          f"{wall:.1f} s")
    _print_warnings(summ["warnings"])
    print(f"wrote {args.out}/summary.json")
    return 0


def _cmd_compare(args) -> int:
    with _figure_workers(True) as workers:  # before JAX is imported
        from . import outputs

        scene = _load_scene(args)
        bare = scene.without_entrainment()
        with _kept_programs() as store:
            with_e, wall_e = _run_scene(scene, "with entrainment", store)
            without, wall_n = _run_scene(bare, "without entrainment", store)
            summ = {"with_entrainment": outputs.summary(scene, with_e, wall_e),
                    "without_entrainment": outputs.summary(bare, without, wall_n)}
            with outputs.AtomicDir(args.out) as tmp, workers:  # (as in `_cmd_run`)
                workers.send(outputs.figure_data(
                    scene, with_e, other=without,
                    observations=summ["with_entrainment"]["observations"]), tmp)
                outputs.write_json(summ, tmp / "summary.json")
                outputs.write_timeseries(with_e, tmp / "timeseries_with_entrainment.csv")
                outputs.write_timeseries(without, tmp / "timeseries_without_entrainment.csv")
                workers.finish()
    for k, v in summ.items():
        print(f"{k:20s} runout {v['runout_distance_m']:8.1f} m  max front velocity "
              f"{v['max_front_velocity_mps']:6.2f} m/s  final volume {v['final_volume_m3']:.4g} m^3")
        _print_warnings(v["warnings"])
    print(f"wrote {args.out}/summary.json")
    return 0


def _calibration_problem(args, bounds=None, quick_compile: bool = True):
    from . import scene as sc

    try:
        from calibrate import DEFAULT_FREE, Problem
        from calibrate.report import load_observations_file
    except ImportError as err:  # pragma: no cover - packaging error
        raise UserError(f"the calibrate package is not installed ({err})") from None
    scene = _load_scene(args)
    try:
        if getattr(args, "observations", None):
            scene = scene.with_observations(load_observations_file(args.observations),
                                            args.observations)
        free = [k.strip() for k in args.free.split(",")] if args.free else list(DEFAULT_FREE)
        return Problem(scene, free, bounds, store=_executable_store(quick_compile))
    except sc.SceneError as err:
        raise UserError(str(err)) from None


def _print_resolution(check) -> None:
    if isinstance(check, str):
        print(f"resolution: not checked: {check}")
    elif check is not None:
        print(f"resolution: at {check.finer_n_slices} slices the misfit is "
              f"{check.misfit_finer:.4g}; the fit holds there: {check.holds}")
        _print_warnings(check.notes)


def _check_resolution_factor(factor: int) -> None:
    if factor == 1 or factor < 0:
        raise UserError(f"--resolution-factor must be 0 (no check) or >= 2, got {factor}")


def _resolution_check(problem, result, factor: int):
    """`calibrate.resolution.resolution_check` at the fit's optimum with `factor` times the
    slices; None for a factor of 0 (which still warns where the fit's own run ran out of
    steps); the reason, where the finer scene cannot be made."""
    from calibrate.resolution import budget_note, ran_out_of_steps, resolution_check

    from . import scene as sc

    if factor == 0:
        if ran_out_of_steps(problem, result.p):
            _print_warnings([budget_note(int(problem.scene.data["source"]["n_slices"]))])
        return None
    try:
        return resolution_check(problem, result.p, result.residuals, factor)
    except sc.SceneError as err:
        return str(err)


def _budgeted(problem):
    """The problem with a step budget its start's run fits in (`with_budget_for`), and the
    note saying where it was raised (printed; a list, empty where it was not)."""
    from calibrate.resolution import with_budget_for

    problem, note = with_budget_for(problem, problem.p_scene)
    if note:
        _print_warnings([note])
    return problem, [note] if note else []


def _fit_finished(problem, fit_from, starts: int, notes: list):
    """`fit_from(problem, problem.p_scene, starts)`, continued from its optimum p
    (`fit_from(problem, p, 1)`, the budget raised) where the optimum's run runs out of
    steps (`refit_until_finished`). Returns the problem, the fit and the step budget's
    record for the report (`notes`: the start's)."""
    from calibrate.resolution import refit_until_finished

    result = fit_from(problem, problem.p_scene, starts)
    problem, result, refits = refit_until_finished(
        problem, result, lambda pr, p: fit_from(pr, p, 1))
    _print_warnings(refits)
    return problem, result, {"max_steps": problem.config.step_budget, "notes": notes + refits}


def _cmd_calibrate(args) -> int:
    from calibrate import fit, laplace
    from calibrate.report import write_calibration

    problem = _calibration_problem(args)
    if not problem.obs:
        raise UserError(f"{args.scene}: the scene declares no observations (give "
                        "--observations FILE.json)")
    if args.starts < 1 or args.max_iter < 1:
        raise UserError("--starts and --max-iter must be >= 1")
    _check_resolution_factor(args.resolution_factor)
    problem, notes = _budgeted(problem)
    problem, result, budget = _fit_finished(problem, lambda pr, start, starts: fit(
        pr, optimizer=args.optimizer, starts=starts, max_iter=args.max_iter,
        gradient_mode=args.gradient_mode, start_p=start, spread=0.3), args.starts, notes)
    unc = laplace(problem, result.p, fit=result)
    sim = problem.simulated_from_residuals(result.residuals)
    sim_best = {o.label: v for o, v in zip(problem.obs, sim, strict=True)}
    check = _resolution_check(problem, result, args.resolution_factor)
    from . import outputs

    with outputs.AtomicDir(args.out) as tmp:
        written = write_calibration(problem, result, unc, sim_best, tmp, check, budget)
    for k, v, e in zip(problem.free, result.p, unc.standard_errors, strict=True):
        print(f"{k:32s} {v:10.4g} ± {e:.3g}")
    print(f"misfit {result.misfit:.4g} after {result.iterations} iterations "
          f"({result.time_s:.0f} s); identifiable: {unc.identifiable}")
    for note in unc.notes:
        print(f"  - {note}")
    if written["fit_check"]["note"]:
        print(f"fit: {written['fit_check']['note']}")
    _print_resolution(check)
    print(f"report: {args.out}/report.md")
    return 0


def _cmd_posterior(args) -> int:
    from calibrate import fit, laplace
    from calibrate.posterior import parse_priors, predictive, sample
    from calibrate.report import write_posterior

    least = {"samples": 4, "warmup": 10, "chains": 2, "max_iter": 1, "max_tree_depth": 1,
             "predictive_draws": 1}  # R-hat needs 2 chains and 4 draws each
    for name, lo in least.items():
        if getattr(args, name) < lo:
            raise UserError(f"--{name.replace('_', '-')} must be >= {lo}")
    problem = _calibration_problem(args, quick_compile=False)  # (thousands of calls)
    in_scene = [f"{k}={v}" for k, v in problem.scene.data["priors"].items()
                if k in problem.free]  # the scene's priors of the keys freed here
    priors = parse_priors(in_scene, problem.free) | parse_priors(args.prior, problem.free)
    bounds = {k: p.bounds for k, p in priors.items() if p.bounds}
    if bounds:
        problem = _calibration_problem(args, bounds, quick_compile=False)
    if not problem.obs:
        raise UserError(f"{args.scene}: the scene declares no observations (give "
                        "--observations FILE.json)")
    _check_resolution_factor(args.resolution_factor)
    problem, notes = _budgeted(problem)
    problem, best, budget = _fit_finished(problem, lambda pr, start, starts: fit(
        pr, optimizer="lm", starts=starts, max_iter=args.max_iter, start_p=start), 1, notes)
    unc = laplace(problem, best.p, fit=best)
    check = _resolution_check(problem, best, args.resolution_factor)
    post = sample(problem, best.p, unc.covariance, priors=priors, chains=args.chains,
                  warmup=args.warmup, draws=args.samples, seed=args.seed,
                  max_tree_depth=args.max_tree_depth, metric=args.metric,
                  sampler=args.sampler,
                  progress=_fraction_progress(f"NUTS draws ({args.chains} chains)"),
                  warmup_progress=_count_progress(
                      "surrogate design" if args.sampler == "surrogate" else "NUTS warm-up",
                      "Jacobians"))
    pred = predictive(problem, post, max_draws=args.predictive_draws,
                      progress=_fraction_progress("posterior predictive"))
    from . import outputs

    with outputs.AtomicDir(args.out) as tmp:
        write_posterior(problem, best, unc, post, pred, tmp, check, budget)
    for k, v in post.summary().items():
        print(f"{k:32s} {v['q50']:10.4g}  [5 %: {v['q05']:.4g}, 95 %: {v['q95']:.4g}]  "
              f"R-hat {v['rhat']:.3f}  ESS {v['ess']:.0f}")
    print(f"{post.samples_p.shape[0]} chains x {post.samples_p.shape[1]} draws, "
          f"{int(post.chains.divergences.sum())} divergences, {post.time_s:.0f} s")
    _print_warnings(post.notes)
    if pred.unfinished:
        _print_warnings([_unfinished_note(pred.unfinished, pred.draws_used,
                                          "posterior predictive draws")])
    _print_resolution(check)
    print(f"report: {args.out}/report.md")
    return 0


def _cmd_ensemble(args) -> int:
    if args.n < 1 or args.batch < 1 or args.threads < 0:
        raise UserError("--n and --batch must be >= 1, --threads >= 0")
    if args.vary and args.from_posterior:
        raise UserError("give --vary or --from-posterior, not both")
    _join_processes(args)  # before anything (blackjax's import included) starts JAX
    import time

    import jax
    import numpy as np

    from calibrate import Problem
    from calibrate.ensemble import (FIGURES, finish_members, hazard, parse_thresholds,
                                    run_members, summarise)
    from calibrate.report import write_ensemble

    from . import scene as sc

    thresholds = parse_thresholds(args.thresholds)
    scene = _load_scene(args)
    lead = jax.process_index() == 0  # the process that reports and writes DIR
    keys, params, spec = _ensemble_members(args)
    try:
        problem = Problem(scene, keys, need_free=False,
                          store=_executable_store(quick_compile=False))
    except sc.SceneError as err:
        raise UserError(str(err)) from None
    if list(problem.free) != keys:
        dropped = sorted(set(keys) - set(problem.free))
        raise UserError(f"--vary {', '.join(dropped)}: the scene has no entrainment law")
    for j, k in enumerate(keys):  # members outside a key's physical range are refused
        lo, hi = problem.bounds[k]
        out = int(np.sum((params[:, j] < lo) | (params[:, j] > hi)))
        if out:
            flag = "--from-posterior" if args.from_posterior else "--vary"
            raise UserError(f"{flag} {k}: {out} of {len(params)} members fall outside the "
                            f"key's physical range {lo:g}-{hi:g}; narrow the distribution")
    t0 = time.perf_counter()
    threads = args.threads or None  # 0: every core this process may run on
    members = run_members(problem, params, batch=args.batch, threads=threads,
                          progress=_fraction_progress("ensemble", len(params), "members")
                          if lead else None)
    members, budget_note = finish_members(problem, members, batch=args.batch, threads=threads)
    if not lead:
        return 0
    data = summarise(problem, members) | {
        "members": [dict(zip(keys, map(float, p), strict=True)) | dict(zip(
            FIGURES, map(float, f), strict=True))
            for p, f in zip(members.params, members.figures, strict=True)],
        "n": len(params), "seed": args.seed, "vary": spec, "batch": args.batch,
        "threads": members.threads,
        "devices": len(jax.devices()), "processes": jax.process_count(),
        "members_per_s": members.per_s,
        "run_s": members.time_s, "compile_s": members.compile_s,
        "time_s": time.perf_counter() - t0,
        "thresholds": {k: list(v) for k, v in thresholds.items()},
        "non_finite_members": int(np.sum(~np.all(np.isfinite(members.figures), axis=1))),
        "unfinished_members": int(np.sum(members.unfinished)),
        "step_budget_raised": budget_note,
        "scene": scene.data["scene"]["name"],
        "reconstructed_profile": scene.data["scene"]["reconstructed_profile"]}
    from . import outputs

    with outputs.AtomicDir(args.out) as tmp:
        write_ensemble(problem, members, data, hazard(members, thresholds), tmp)
    for k, v in data["outputs"].items():
        print(f"{k:32s} {v['q50']:10.4g}  [5 %: {v['q05']:.4g}, 95 %: {v['q95']:.4g}]")
    print(f"{len(params)} members, {members.per_s:.2f} members/s; wrote {args.out}/ensemble.json")
    if data["non_finite_members"]:
        _print_warnings([f"{data['non_finite_members']} members gave non-finite outputs; "
                         "their quantiles are not to be used (docs/hard_cases.md)"])
    if budget_note:
        _print_warnings([budget_note])
    if data["unfinished_members"]:
        _print_warnings([_unfinished_note(data["unfinished_members"], len(params), "members")])
    return 0


def _unfinished_note(k: int, n: int, what: str) -> str:
    return (f"{k} of {n} {what} ran out of steps before their end: their outputs are "
            "unfinished runs', and the quantiles count them as they are; raise "
            "numerics.max_steps (--set numerics.max_steps=N)")


def _ensemble_members(args):
    """(keys, member parameters (members, keys), what each key was drawn from): evenly
    spaced draws of --from-posterior, or --n draws of the --vary distributions."""
    import numpy as np

    from calibrate.ensemble import draw_members, parse_vary

    if not args.from_posterior:
        vary = parse_vary(args.vary)
        return list(vary), draw_members(vary, args.n, args.seed), {k: str(v) for k, v in
                                                                   vary.items()}
    try:
        samples = json.loads(open(args.from_posterior).read())["samples"]
        keys = list(samples)
        draws = np.stack([np.asarray(samples[k], dtype=float) for k in keys], axis=1)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UserError(f"--from-posterior {args.from_posterior}: not a posterior.json "
                        f"with samples ({err})") from None
    if not len(draws) or not keys:
        raise UserError(f"--from-posterior {args.from_posterior}: no samples in it")
    pick = np.linspace(0, len(draws) - 1, min(args.n, len(draws))).astype(int)
    return keys, draws[pick], {k: "posterior draws" for k in keys}


def _join_processes(args) -> None:
    """With --coordinator: join JAX's multi-process runtime as process --process-id of
    --num-processes (before any JAX computation; docs/benchmarks.md)."""
    given = [args.coordinator is not None, args.num_processes is not None,
             args.process_id is not None]
    if not any(given):
        return
    if not all(given):
        raise UserError("--coordinator, --num-processes and --process-id go together")
    if args.num_processes < 1:
        raise UserError("--num-processes must be >= 1")
    if not 0 <= args.process_id < args.num_processes:
        raise UserError(f"--process-id {args.process_id}: must be in 0..{args.num_processes - 1}")
    host, sep, port = args.coordinator.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UserError(f"--coordinator {args.coordinator}: expected HOST:PORT")
    import jax

    try:
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes,
                                   process_id=args.process_id,
                                   initialization_timeout=args.join_timeout_s)
    except Exception as err:  # XLA's runtime errors: a coordinator that never answers, ...
        raise UserError(f"--coordinator {args.coordinator}: could not join the "
                        f"{args.num_processes} processes ({str(err).splitlines()[0]})") from None


def _cmd_sensitivity(args) -> int:
    from calibrate import (central_elasticities, elasticities, front_crosses_breaks,
                           one_at_a_time, smoothness_runs)
    from calibrate.fit import as_set_options
    from calibrate.report import write_sensitivity

    problem = _calibration_problem(args)
    steps = (-0.2, -0.1, 0.1, 0.2)
    elast = elasticities(problem, problem.p_scene)
    runs = smoothness_runs(problem, problem.p_scene)
    central = central_elasticities(problem, problem.p_scene, runs=runs)
    breaks = front_crosses_breaks(problem, problem.p_scene, runs)
    oat = one_at_a_time(problem, problem.p_scene, steps)
    from . import outputs

    with outputs.AtomicDir(args.out) as tmp:
        flags, smoother = write_sensitivity(problem, problem.p_scene, elast, central, oat,
                                            steps, tmp, breaks)
    _print_warnings([f"rough output, autodiff and central difference disagree: {f}"
                     for f in flags])
    if smoother:
        print("a smoother forward map for these outputs (sensitivity.md): "
              + " ".join(as_set_options(smoother)))
    print(f"wrote {args.out}/sensitivity.md")
    return 0


def _find_benchmarks(folder: str | None):
    """benchmarks/bench.py of a jaxflow checkout: `folder`, ./benchmarks, or the one beside
    the package source (an editable install). The benchmarks are scripts, not library code
    (the NumPy baseline lives there), so a wheel install has none."""
    from pathlib import Path

    here = Path(__file__).resolve().parent.parent / "benchmarks"
    candidates = [Path(folder)] if folder else [Path.cwd() / "benchmarks", here]
    for c in candidates:
        if (c / "bench.py").is_file():
            return c / "bench.py"
    where = folder if folder else "./benchmarks or beside the package"
    raise UserError(f"--benchmarks: no bench.py in {where}; run `jaxflow bench` from a jaxflow "
                    "checkout (or pass --benchmarks DIR)")


def _cmd_profile(args) -> int:
    import os
    import tempfile
    from pathlib import Path

    from .gis import GisError, parse_points, profile_from_dem

    try:
        points = parse_points(args.points) if args.points is not None else None
        prof = profile_from_dem(args.dem, line=args.line, points=points,
                                spacing_m=args.spacing_m, channel=args.channel)
    except GisError as err:
        raise UserError(str(err)) from None
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    os.close(fd)
    try:
        prof.write_csv(tmp)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    drop = prof.z_m[0] - prof.z_m[-1]
    print(f"{len(prof.x_m)} samples over {prof.x_m[-1]:.1f} m, z {prof.z_m.max():.1f} to "
          f"{prof.z_m.min():.1f} m (drop {drop:.1f} m)"
          + (f", width {prof.width_m.min():.1f}-{prof.width_m.max():.1f} m"
             if prof.width_m is not None else "") + f"; wrote {out}")
    return 0


def _profile_parser(sub) -> None:
    p = sub.add_parser("profile", help="a scene profile (x_m, z_m[, width_m]) from a DEM "
                       "along a line (needs the gis extra)",
                       description="Sample a DEM along a line into a profile CSV for a "
                       "scene's [profile] csv (and [width] csv with --channel).")
    p.add_argument("dem", help="a raster GDAL reads (GeoTIFF, ESRI ASCII grid, ...), in a "
                   "projected CRS (metres)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--line", help="a GeoJSON file with a LineString, in the DEM's CRS")
    where.add_argument("--points", help="'x1,y1 x2,y2 ...' in the DEM's CRS")
    p.add_argument("--out", required=True, help="the CSV to write (only on success)")
    p.add_argument("--spacing-m", type=float, default=10.0,
                   help="sample spacing along the line (default 10 m)")
    p.add_argument("--channel", default=None, help="a GeoJSON Polygon of the channel: adds "
                   "the width_m column (its cross-section perpendicular to the line)")
    p.set_defaults(func=_cmd_profile)


def _cmd_bench(args) -> int:
    import importlib.util

    script = _find_benchmarks(args.benchmarks)
    spec = importlib.util.spec_from_file_location("jaxflow_bench", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    argv = (["--quick"] if args.quick else []) + (["--json"] if args.json else [])
    argv += (["--out", args.out] if args.out else []) + (
        ["--markdown", args.markdown] if args.markdown else []) + (
        ["--section", args.section] if args.section else [])
    return module.main(argv)


def _bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="work-precision benchmarks (benchmarks/bench.py)",
                       description="Work-precision benchmarks: error vs time of every "
                       "numerical knob, against diffrax, scipy and a NumPy baseline.")
    p.add_argument("--quick", action="store_true", help="fewer settings (a few minutes)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", default=None, help="write the full results to this JSON file")
    p.add_argument("--markdown", default=None, help="write the tables to this file")
    p.add_argument("--section", default=None, metavar="NAME",
                   help="run one section of benchmarks/bench.py alone (an unknown name "
                   "is refused with the list) and print its JSON (no headline)")
    p.add_argument("--benchmarks", default=None, metavar="DIR",
                   help="the benchmarks folder (default ./benchmarks)")
    p.set_defaults(func=_cmd_bench)


def _scene_parser(sub, name, help_, func, entrainment_flag=True) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help_, description=help_)
    p.add_argument("scene", help="scene TOML file (see cases/README.md)")
    p.add_argument("--out", required=True, help="output folder (written only on success)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scene key (TOML value syntax); repeatable")
    if entrainment_flag:
        p.add_argument("--no-entrainment", action="store_true", help="switch entrainment off")
    p.set_defaults(func=func)
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxflow",
        description="Differentiable debris-flow runout with progressive-scouring entrainment.",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"jaxflow {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _rate_parser(sub)
    _bench_parser(sub)
    _profile_parser(sub)
    p = _scene_parser(sub, "run", "run a scene and write its summary, time series and figures",
                      _cmd_run)
    p.add_argument("--no-figures", action="store_true", help="skip the figures (drawn by "
                   "two worker processes beside the run where there are two cores or more)")
    _scene_parser(sub, "compare", "run a scene with and without entrainment, side by side",
                  _cmd_compare, entrainment_flag=False)
    _ensemble_parser(sub)
    for name, help_, func in (
            ("calibrate", "back-analyse a scene's free parameters from its observations",
             _cmd_calibrate),
            ("sensitivity", "autodiff elasticities and the one-at-a-time study (Fig. 5-7)",
             _cmd_sensitivity),
            ("posterior", "the posterior of a scene's free parameters by NUTS, from the "
             "back-analysis's optimum (docs/calibration.md)", _cmd_posterior)):
        p = _scene_parser(sub, name, help_, func, entrainment_flag=False)
        p.add_argument("--free", default="", help="comma-separated scene keys (default "
                       "entrainment.alpha0_mean_deg,basal.friction_deg,basal.turbulence_ms2)")
        p.add_argument("--observations", default=None, metavar="FILE.json",
                       help="observations replacing the scene's (keys as in summary.json)")
        if name == "calibrate":
            _calibrate_options(p)
        if name == "posterior":
            _posterior_options(p)
    return parser


def _ensemble_parser(sub) -> None:
    p = _scene_parser(sub, "ensemble", "probabilistic runout: members drawn from "
                      "distributions of scene keys (or a posterior), quantiles and hazard "
                      "maps", _cmd_ensemble, entrainment_flag=False)
    p.add_argument("--n", type=int, default=100, help="members (default 100)")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=DIST",
                   help="uniform(a,b), loguniform(a,b), normal(m,s), lognormal(median,sd_ln), "
                   "triangular(a,c,b); repeatable")
    p.add_argument("--from-posterior", default=None, metavar="posterior.json",
                   help="members from the draws of `jaxflow posterior` (evenly spaced)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=1, help="members vmapped per program "
                   "(default 1: each member alone, measured faster on CPU)")
    p.add_argument("--threads", type=int, default=0, help="members run at once, each on "
                   "a thread of its own (default 0: one per core this process may run on)")
    p.add_argument("--thresholds", nargs="*", default=[], metavar="NAME=v1,v2",
                   help="hazard thresholds: height_m=0.5,1,2 velocity_mps=1,5,10 "
                   "erosion_m=0.5,1,2 (the defaults)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="several hosts: the address of process 0, which every process "
                   "gives (JAX's multi-process runtime); process 0 writes DIR")
    p.add_argument("--num-processes", type=int, default=None, help="with --coordinator")
    p.add_argument("--process-id", type=int, default=None, help="with --coordinator: 0..N-1")
    p.add_argument("--join-timeout-s", type=int, default=300,
                   help="with --coordinator: how long to wait for every process (default 300)")


def _calibrate_options(p) -> None:
    p.add_argument("--optimizer", choices=("lm", "lbfgs", "adam"), default="lm",
                   help="Levenberg-Marquardt (default; docs/calibration.md), L-BFGS or Adam")
    p.add_argument("--starts", type=int, default=1, help="multi-start points (the first at "
                   "the scene's values)")
    p.add_argument("--max-iter", type=int, default=12)
    p.add_argument("--gradient-mode", choices=("auto", "forward", "reverse"), default="auto",
                   help="auto: forward for 1 free key, else reverse")
    _resolution_option(p)


def _resolution_option(p) -> None:
    p.add_argument("--resolution-factor", type=int, default=2, metavar="K",
                   help="run the calibrated parameters again with K times the scene's slices "
                   "and report each observation's shift (default 2; 0: no check; "
                   "docs/calibration.md)")


def _posterior_options(p) -> None:
    p.add_argument("--samples", type=int, default=250, help="draws per chain after warm-up "
                   "(default 250)")
    p.add_argument("--warmup", type=int, default=200, help="window-adaptation steps per "
                   "chain (default 200)")
    p.add_argument("--chains", type=int, default=4, help="chains (default 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--prior", action="append", default=[], metavar="KEY=PRIOR",
                   help="a free key's prior: uniform (default), loguniform, uniform(a,b), "
                   "loguniform(a,b) (these set the bounds), normal(mean,sd), "
                   "lognormal(median,sd_ln); repeatable; over the scene's [priors]")
    p.add_argument("--max-iter", type=int, default=12, help="Levenberg-Marquardt iterations "
                   "for the starting point (default 12)")
    p.add_argument("--max-tree-depth", type=int, default=6, help="NUTS trajectory doublings "
                   "at most (default 6: 63 leapfrog steps)")
    # calibrate.posterior.METRICS and SAMPLERS, not imported here: blackjax's import starts
    # JAX, which `jaxflow ensemble --coordinator` must join first
    p.add_argument("--metric", choices=("adapted", "gauss-newton"), default="adapted",
                   help="the mass matrix: adapted in Stan's warm-up windows (default), or the "
                   "Gauss-Newton covariance at the optimum kept, the warm-up tuning the step "
                   "size only (for short warm-ups; docs/calibration.md)")
    p.add_argument("--sampler", choices=("surrogate", "solver"), default="surrogate",
                   help="surrogate (default): NUTS on a surrogate of the residuals fitted to "
                   "the solver's Jacobians, every move accepted again by the solver (one "
                   "forward run per chain and draw; the draws are the exact posterior's); "
                   "solver: every leapfrog step's gradient from the solver (on Tsing Shan ~12 h "
                   "estimated against 4 min; docs/calibration.md)")
    p.add_argument("--predictive-draws", type=int, default=100, help="posterior draws run "
                   "for the predictive (default 100)")
    _resolution_option(p)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _check_outputs(args)
        return args.func(args)
    except (UserError, ValueError, OSError) as err:  # (OSError: a disk full or removed)
        print(f"jaxflow {args.command}: error: {err}", file=sys.stderr)
        return 2
    finally:
        if argv is None:  # the command's own process, about to exit
            # Python's shutdown sweeps every object for reference cycles (0.3-0.9 s after a
            # run on the 2-core development machine); frozen objects are skipped.
            import gc

            gc.freeze()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
