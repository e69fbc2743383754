"""What `jaxflow calibrate`, `jaxflow sensitivity` and `jaxflow posterior` write."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np

from jaxflow.outputs import subplots, write_json

from .fit import (MAIN_OUTPUTS, SMOOTH_SETTINGS, SMOOTHNESS_STEPS, SMOOTHNESS_TOLERANCE,
                  FitResult, Uncertainty, as_set_options, fit_check, rough_elasticities,
                  smooth_settings_apply, tangent_blew_up)
from .posterior import (ENVELOPES, RHAT_LIMIT, Posterior, Predictive, pinned_combinations,
                        posterior_correlation)
from .problem import OUTPUTS, Problem
from .resolution import CHAOS_TOLERANCE_SD, PERTURBATION, TOLERANCE_SD, ResolutionCheck


def calibration_dict(problem: Problem, fit: FitResult, unc: Uncertainty) -> dict:
    names = list(problem.free)
    return {
        "scene": problem.scene.data["scene"]["name"],
        "free": names,
        "parameters": dict(zip(names, map(float, fit.p), strict=True)),
        "scene_values": dict(zip(names, map(float, problem.p_scene), strict=True)),
        "bounds": {k: list(v) for k, v in problem.bounds.items()},
        "standard_errors": dict(zip(names, map(float, unc.standard_errors), strict=True)),
        "correlation": np.asarray(unc.correlation).tolist(),
        "identifiable": unc.identifiable,
        "identifiability_notes": unc.notes,
        "misfit": fit.misfit,
        "residuals": {o.label: float(r) for o, r in zip(problem.obs, fit.residuals, strict=True)},
        "fit_check": dataclasses.asdict(fit_check(problem, fit.residuals)),
        "observations": {o.label: {"value": o.value, "sd": o.sd} for o in problem.obs},
        "history": fit.history,
        "starts": {"points": np.asarray(fit.starts_p).tolist(),
                   "ends": np.asarray(fit.ends_p).tolist(), "final_misfits": fit.all_misfits},
        "iterations": fit.iterations,
        "converged": fit.converged,
        "optimizer": fit.optimizer,
        "gradient_mode": fit.gradient_mode,
        "time_s": fit.time_s,
        "thesis_results": problem.scene.data["thesis_results"],
        "reconstructed_profile": problem.scene.data["scene"]["reconstructed_profile"],
    }


def _stopping(fit: FitResult) -> str:
    """How the fit ended, in words: converged; stopped where the simulation's tangent blew
    up (`calibrate.fit.tangent_blew_up`: its steps vanish there); or stopped with the
    misfit's last change, set beside the 0.5 by which one standard error of a parameter
    raises it."""
    if fit.converged:
        return "converged"
    if tangent_blew_up(fit.jacobian, fit.p):
        return ("not converged: the simulation's tangent blew up at the last point, so the "
                "steps vanished there (the notes below)")
    if len(fit.history) < 2:
        return "not converged"
    change = abs(fit.history[-2] - fit.history[-1])
    return (f"not converged: stopped with the misfit still changing by {change:.1e} in its "
            "last iteration (one standard error of a parameter raises it by 0.5; "
            "--max-iter for more iterations)")


def write_calibration(problem: Problem, fit: FitResult, unc: Uncertainty, sim_best: dict,
                      out: Path, resolution: ResolutionCheck | str | None = None,
                      budget: dict | None = None) -> dict:
    """calibration.json, report.md and the figures; `resolution`: the resolution check at
    the optimum, or why it was not made (None: not asked for); `budget`: the step budget
    the fit ran with, {"max_steps": N, "notes": [where and why it was raised]}. Returns
    what calibration.json holds."""
    data = calibration_dict(problem, fit, unc)
    data["simulated_at_optimum"] = sim_best
    if resolution is not None:
        data["resolution"] = _resolution_dict(problem, resolution)
    if budget is not None:
        data["step_budget"] = budget
    write_json(data, out / "calibration.json")

    fig, ax = subplots(figsize=(5, 3.5))
    ax.semilogy(range(len(fit.history)), np.maximum(fit.history, 1e-300))
    ax.set(xlabel="iteration", ylabel="misfit ½Σr²", title="misfit history (best start)")
    fig.tight_layout()
    fig.savefig(out / "misfit_history.png", dpi=110)

    fig, ax = subplots(figsize=(6, max(2.5, 0.5 * len(problem.obs) + 1)))
    labels = [o.label for o in problem.obs]
    sim = [sim_best[o.label] / o.value for o in problem.obs]
    ax.errorbar(np.ones(len(labels)), range(len(labels)),
                xerr=[o.sd / o.value for o in problem.obs], fmt="ks", label="observed ± sd")
    ax.plot(sim, range(len(labels)), "ro", label="calibrated")
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.axvline(1, color="0.7")
    ax.set(xlabel="value / observed", title="fit vs observations")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fit.png", dpi=110)

    fig, ax = subplots(figsize=(4.5, 4))
    corr = np.nan_to_num(np.asarray(unc.correlation))
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="coolwarm")
    ax.set_xticks(range(len(problem.free)), problem.free, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(problem.free)), problem.free, fontsize=7)
    for i in range(len(corr)):
        for j in range(len(corr)):
            ax.text(j, i, f"{corr[i, j]:.2f}", ha="center", va="center", fontsize=8)
    fig.colorbar(im, ax=ax)
    ax.set_title("parameter correlation")
    fig.tight_layout()
    fig.savefig(out / "correlation.png", dpi=110)

    lines = _heading(f"Back-analysis of {data['scene']}", data, "the calibrated values")
    lines += [f"{fit.optimizer} from {len(fit.all_misfits)} starts, {fit.iterations} iterations, "
              f"{fit.time_s:.0f} s, gradients by {fit.gradient_mode} mode; "
              f"{_stopping(fit)}; misfit ½Σr² = {fit.misfit:.4g}.", "",
              "| parameter | calibrated | ± standard error | scene (thesis) value | bounds |",
              "| --- | --- | --- | --- | --- |"]
    for k in problem.free:
        lines.append(f"| `{k}` | {data['parameters'][k]:.4g} | {data['standard_errors'][k]:.3g} "
                     f"| {data['scene_values'][k]:.4g} | {problem.bounds[k][0]:g}–"
                     f"{problem.bounds[k][1]:g} |")
    lines += ["", "## Fit", "", "| observation | observed ± sd | calibrated | residual |",
              "| --- | --- | --- | --- |"]
    for o in problem.obs:
        lines.append(f"| {o.label} | {o.value:.4g} ± {o.sd:.3g} | {sim_best[o.label]:.4g} | "
                     f"{data['residuals'][o.label]:+.2f} |")
    if data["fit_check"]["note"]:
        lines += ["", f"- {data['fit_check']['note']}"]
    lines += ["", "## Identifiability", ""] + [f"- {n}" for n in unc.notes]
    if resolution is not None:
        lines += ["", "## Resolution", ""] + _resolution_lines(problem, resolution)
    lines += _budget_lines(budget)
    lines += ["", "![misfit](misfit_history.png) ![fit](fit.png) "
              "![correlation](correlation.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
    return data


def _budget_lines(budget: dict | None) -> list[str]:
    """report.md's step-budget section, where the budget was raised."""
    if not budget or not budget["notes"]:
        return []
    return (["", "## Step budget", "", f"The runs had a budget of {budget['max_steps']} steps "
             "(numerics.max_steps):"] + [f"- {n}" for n in budget["notes"]])


def _resolution_dict(problem: Problem, check: ResolutionCheck | str) -> dict:
    return (check.as_dict(problem) if isinstance(check, ResolutionCheck)
            else {"not_checked": check})


def _resolution_lines(problem: Problem, check: ResolutionCheck | str) -> list[str]:
    if not isinstance(check, ResolutionCheck):
        return [f"Not checked: {check}"]
    n, m = check.n_slices, check.finer_n_slices
    lines = [f"The calibrated parameters run again at {m} slices instead of {n}: each "
             "simulated value's shift in its observation's standard deviations (the final "
             "volume's in log), flagged beyond ±"
             f"{TOLERANCE_SD:g} (docs/calibration.md, \"The resolution check\").", "",
             f"| observation | at {n} slices | at {m} slices | shift (sd) |",
             "| --- | --- | --- | --- |"]
    for o, a, b, d in zip(problem.obs, check.simulated, check.simulated_finer,
                          check.shifts_sd, strict=True):
        mark = " ⚠" if abs(d) > TOLERANCE_SD else ""
        lines.append(f"| {o.label} | {a:.4g} | {b:.4g} | {d:+.2f}{mark} |")
    lines += ["", f"Misfit ½Σr² {check.misfit:.4g} at {n} slices, {check.misfit_finer:.4g} "
              f"at {m}. Under a relative change of {PERTURBATION:g} in every free parameter "
              f"the residuals move by at most {check.perturbed_sd:.2g} sd at {n} slices and "
              f"{check.perturbed_sd_finer:.2g} sd at {m} (a run that moves by more than "
              f"{CHAOS_TOLERANCE_SD:g} sd amplifies perturbations)."]
    notes = check.notes or [f"Every observation's simulated value holds within "
                            f"±{TOLERANCE_SD:g} sd."]
    return lines + [""] + [f"- {note}" for note in notes]


def _heading(title: str, data: dict, what: str) -> list[str]:
    lines = [f"# {title}", ""]
    if data["reconstructed_profile"]:
        lines += ["The profile is a **reconstruction** from the thesis's text, not a survey "
                  f"(see cases/README.md); {what} are for that profile.", ""]
    return lines


STOP_OUTPUTS = ("runout_distance_m", "final_volume_m3")  # set where (and when) the front stops


def _break_cause(crossed) -> str:
    where = ", ".join(f"x = {b.x_m:g} m ({b.above_deg:.1f}° above, {b.below_deg:.1f}° below)"
                      for b in crossed)
    return (f" (the front stops across the profile's slope break at {where} within this "
            "step: the output responds differently either side of it, a feature of the "
            "profile, not of the numerics)")


def _smoother_settings(problem: Problem, rough: np.ndarray, crossed) -> list[str] | None:
    """`fit.SMOOTH_SETTINGS` where a main output's check is flagged without a slope break to
    explain it and the settings would change the run (`fit.smooth_settings_apply`), else
    None."""
    unexplained = any(rough[j, k, i] and not crossed(j, k, i)
                      for j, k, i in np.ndindex(rough.shape) if OUTPUTS[k] in MAIN_OUTPUTS)
    if unexplained and smooth_settings_apply(problem.config):
        return list(SMOOTH_SETTINGS)
    return None


def write_sensitivity(problem: Problem, p, elast: np.ndarray, central: np.ndarray,
                      oat: np.ndarray, steps, out: Path,
                      breaks=None) -> tuple[list[str], list[str] | None]:
    """sensitivity.json, sensitivity.md and sensitivity.png: the autodiff elasticities with
    their central-difference checks (`central`, at `fit.SMOOTHNESS_STEPS`), each
    disagreement flagged, and the one-at-a-time study (`oat` at `steps`). `breaks`
    (`fit.front_crosses_breaks`): the profile's slope breaks the front's stop crosses
    within each step, named as the cause of a flagged runout or final volume. Returns the
    flags (one line each) and the smoother settings offered (`_smoother_settings`, or
    None), for the caller to print."""
    names = list(problem.free)
    cd_names = [f"±{100 * s:g}%" for s in SMOOTHNESS_STEPS]
    rough = rough_elasticities(elast, central)
    crossed = lambda j, k, i: breaks[j][i] if breaks and OUTPUTS[k] in STOP_OUTPUTS else []
    flags = [f"d ln {o} / d ln {n}: autodiff {elast[k, i]:+.3f}, central difference "
             f"{cd_names[j]} {central[j, k, i]:+.3f}"
             + (_break_cause(crossed(j, k, i)) if crossed(j, k, i) else "")
             for i, n in enumerate(names) for k, o in enumerate(OUTPUTS)
             for j in range(len(cd_names)) if rough[j, k, i]]
    per_output = lambda values: {n: dict(zip(OUTPUTS, map(float, values[:, i]), strict=True))
                                 for i, n in enumerate(names)}
    data = {"parameters": dict(zip(names, map(float, p), strict=True)), "outputs": list(OUTPUTS),
            "elasticities": per_output(elast),
            "central_differences": {c: per_output(central[j]) for j, c in enumerate(cd_names)},
            "smoothness_tolerance": SMOOTHNESS_TOLERANCE, "rough": flags,
            "slope_breaks_crossed": {n: {c: [vars(b) for b in breaks[j][i]] for j, c in
                                         enumerate(cd_names)} for i, n in enumerate(names)}
            if breaks else None,
            "one_at_a_time_percent": {n: {f"{100 * s:+.0f}%": dict(zip(
                OUTPUTS, map(float, oat[i, j]), strict=True)) for j, s in enumerate(steps)}
                for i, n in enumerate(names)},
            "steps": list(steps)}
    fig, axes = subplots(2, 3, figsize=(12, 6.5))
    for k, (ax, name) in enumerate(zip(axes.ravel(), OUTPUTS, strict=True)):
        width = 0.8 / (len(steps) + 1)
        for j, s in enumerate(steps):
            ax.bar(np.arange(len(names)) + j * width, oat[:, j, k], width,
                   label=f"{100 * s:+.0f}%")
        ax.bar(np.arange(len(names)) + len(steps) * width, elast[k] * 10, width, color="k",
               label="elasticity × 10%")
        ax.set_xticks(np.arange(len(names)) + 0.4, [n.split(".")[1] for n in names],
                      fontsize=7, rotation=20)
        ax.set_title(name, fontsize=9)
        ax.axhline(0, color="0.6")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("one-at-a-time change (%) vs autodiff elasticity (Fig. 5-7)")
    fig.tight_layout()
    fig.savefig(out / "sensitivity.png", dpi=110)
    tol = f"{100 * SMOOTHNESS_TOLERANCE:g} %"
    verdict = (f"**{len(flags)} of {rough.size} checks disagree by more than {tol}** (marked "
               "⚠): there the output is rough at that scale, and its autodiff slope is the "
               "slope of one piece of it; a gradient-based fit or uncertainty leaning on it "
               "is not to be trusted (docs/calibration.md, Non-smooth outputs)."
               if flags else f"Every autodiff elasticity agrees with its central differences "
               f"within {tol}.")
    lines = ["# Sensitivity", "", "Elasticities d ln y / d ln p by autodiff, each checked by "
             "central differences of the run at " + " and ".join(cd_names) + " of the "
             "parameter; then the thesis's one-at-a-time study (§5.5, Fig. 5-7), % change "
             "of each output.", "", verdict, ""]
    smoother = _smoother_settings(problem, rough, crossed)
    data["smoother_settings"] = smoother
    write_json(data, out / "sensitivity.json")
    if smoother:
        lines += ["Flagged main outputs (runout, final volume, max front speed) not explained "
                  "by a slope break: a smoother forward map of the slices is "
                  + " ".join(f"`{o}`" for o in as_set_options(smoother)) + " (the rear end "
                  "extrapolated, the regularised hold, Newton steps). On the shipped cases "
                  "they left 2 of the 126 main-output checks flagged, one a slope break, "
                  "against 8 as shipped; they change the outputs, and a forward run took "
                  "1.2–1.7x as long (docs/calibration.md, \"The three options together\").",
                  ""]
    if any(rough[j, k, i] and crossed(j, k, i) for j, k, i in np.ndindex(rough.shape)):
        lines += ["Marked (slope break): the front stops on one side of a vertex of the "
                  "profile at p (1 − step) and on the other at p (1 + step), where the bed's "
                  "slope changes, so the runout and what is entrained until the stop respond "
                  "differently either side. The disagreement is the profile's kink (for a "
                  "reconstructed profile, its reconstruction's), not the numerics; the "
                  "autodiff slope is that of the side the front stops on at p.", ""]
    lines += ["| parameter | output | autodiff | " + " | ".join(f"CD {c}" for c in cd_names)
              + " | " + " | ".join(f"{100 * s:+.0f}%" for s in steps) + " |",
              "| --- | --- | --- | " + " | ".join("---" for _ in cd_names) + " | "
              + " | ".join("---" for _ in steps) + " |"]
    for i, n in enumerate(names):
        for k, o in enumerate(OUTPUTS):
            cds = [f"{central[j, k, i]:+.3f}"
                   + (" (slope break)" if rough[j, k, i] and crossed(j, k, i) else "")
                   + (" ⚠" if rough[j, k, i] else "") for j in range(len(cd_names))]
            lines.append(f"| {n} | {o} | {elast[k, i]:+.3f} | " + " | ".join(cds) + " | "
                         + " | ".join(f"{oat[i, j, k]:+.1f}" for j in range(len(steps))) + " |")
    lines += ["", "![sensitivity](sensitivity.png)", ""]
    (out / "sensitivity.md").write_text("\n".join(lines))
    return flags, smoother


def load_observations_file(path: str) -> dict:
    """An observations JSON with the keys of summary.json: scalars as {value, sd},
    stations as lists of {x_m, value, sd}; validated by the scene schema on use."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"--observations {path}: no such file") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"--observations {path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--observations {path}: expected a JSON object")
    return data


def posterior_dict(problem: Problem, fit: FitResult, unc: Uncertainty, post: Posterior,
                   pred: Predictive) -> dict:
    ch = post.chains
    return {
        "scene": problem.scene.data["scene"]["name"],
        "free": list(post.free),
        "priors": {k: str(v) for k, v in post.priors.items()},
        "bounds": {k: list(v) for k, v in problem.bounds.items()},
        "summary": post.summary(),
        "samples": {k: post.flat[:, i].tolist() for i, k in enumerate(post.free)},
        "chains": int(post.samples_p.shape[0]), "draws_per_chain": int(post.samples_p.shape[1]),
        "warmup": int(ch.warmup), "metric": post.metric,
        "divergences": int(ch.divergences.sum()),
        "divergences_per_chain": ch.divergences.astype(int).tolist(),
        "acceptance_per_chain": ch.acceptance.tolist(),
        "leapfrog_steps_per_draw": ch.integration_steps.tolist(),
        "step_size_per_chain": ch.step_size.tolist(),
        "converged": bool(np.all(post.rhat <= RHAT_LIMIT)),
        "notes": post.notes,
        "pinned": pinned_combinations(post.free, post.flat, post.priors, problem.bounds),
        "correlation": posterior_correlation(post.flat).tolist(),
        "predictive": pred.figures | pred.observations,  # an observed figure keeps its sd
        "predictive_draws": pred.draws_used,
        "predictive_unfinished_draws": pred.unfinished,
        "optimum": dict(zip(post.free, map(float, fit.p), strict=True)),
        "laplace_standard_errors": dict(zip(post.free, map(float, unc.standard_errors),
                                            strict=True)),
        "time_s": post.time_s, "warmup_s": ch.warmup_s, "sampling_s": ch.sampling_s,
        "sampler": post.sampler,
        "gradient_evaluations": post.points,  # the solver's Jacobians
        "forward_runs": post.runs,
        "exact_acceptance_per_chain": (None if ch.exact_acceptance is None
                                       else ch.exact_acceptance.tolist()),
        "surrogate": post.surrogate,
        "reconstructed_profile": problem.scene.data["scene"]["reconstructed_profile"],
    }


def write_posterior(problem: Problem, fit: FitResult, unc: Uncertainty, post: Posterior,
                    pred: Predictive, out: Path,
                    resolution: ResolutionCheck | str | None = None,
                    budget: dict | None = None) -> dict:
    """posterior.json, envelopes.csv, report.md and its figures (corner, traces, the
    predictive against the observations, the envelopes along the profile); `resolution`:
    the resolution check at the starting optimum, or why it was not made; `budget`: as in
    `write_calibration`."""
    data = posterior_dict(problem, fit, unc, post, pred)
    if resolution is not None:
        data["resolution"] = _resolution_dict(problem, resolution)
    if budget is not None:
        data["step_budget"] = budget
    write_json(data, out / "posterior.json")
    _write_envelopes_csv(pred, out / "envelopes.csv")
    _corner_figure(problem, fit, unc, post, out / "corner.png")
    _trace_figure(post, out / "trace.png")
    _predictive_figure(problem, pred, out / "predictive.png")
    _envelope_figure(pred, out / "envelopes.png")
    lines = _heading(f"Posterior of {data['scene']}", data, "the posterior draws")
    mass = ("adapted in Stan's windows" if post.metric == "adapted" else
            "the Gauss–Newton covariance, kept")
    lines += [f"NUTS, {data['chains']} chains × {data['draws_per_chain']} draws after "
              f"{data['warmup']} warm-up steps (mass matrix: {mass}), {post.time_s:.0f} s; "
              f"started at the Levenberg–Marquardt optimum (misfit {fit.misfit:.4g}); "
              f"{data['divergences']} divergences.", ""]
    if post.sampler == "surrogate":
        acc = ", ".join(f"{a:.2f}" for a in data["exact_acceptance_per_chain"])
        lines += [f"NUTS ran on a surrogate of the residuals fitted to the solver's Jacobians "
                  f"at {post.surrogate['design_points']} design points "
                  f"({post.surrogate['rounds']} rounds); each move was accepted again by the "
                  f"solver's own log-posterior (delayed acceptance, {post.runs} forward runs), "
                  f"so the draws are the exact posterior's. The solver kept {acc} of the "
                  "surrogate's moves per chain.", ""]
    else:
        lines += [f"Every leapfrog step's gradient came from the solver ({post.points} "
                  "Jacobians).", ""]
    lines += ["## Diagnostics", ""] + ([f"- **{n}**" for n in post.notes] or [
        "- R-hat ≤ 1.05 and no divergences: the chains agree."]) + [""]
    lines += ["| parameter | prior | mean | sd | 5 % | 50 % | 95 % | R-hat | ESS | "
              "optimum ± Gauss–Newton se |", "| --- | --- | --- | --- | --- | --- | --- | --- "
              "| --- | --- |"]
    for k, v in data["summary"].items():
        lines.append(f"| `{k}` | {data['priors'][k]} on {problem.bounds[k][0]:g}–"
                     f"{problem.bounds[k][1]:g} | {v['mean']:.4g} | {v['sd']:.3g} | "
                     f"{v['q05']:.4g} | {v['q50']:.4g} | {v['q95']:.4g} | {v['rhat']:.3f} | "
                     f"{v['ess']:.0f} | {data['optimum'][k]:.4g} ± "
                     f"{data['laplace_standard_errors'][k]:.3g} |")
    lines += ["", "## What the observations pin", ""] + ([f"- {n}" for n in data["pinned"]] or [
        "- One free key: its quantiles above say it all."])
    if len(post.free) > 1:
        short = [k.split(".")[-1] for k in post.free]
        lines += ["", "Posterior correlation:", "", "| | " + " | ".join(short) + " |",
                  "| --- " * (len(short) + 1) + "|"]
        lines += [f"| {a} | " + " | ".join(f"{c:+.3f}" for c in row) + " |"
                  for a, row in zip(short, data["correlation"], strict=True)]
    lines += ["", f"## Posterior predictive ({pred.draws_used} draws)", "",
              "| quantity | observed ± sd | 5 % | 50 % | 95 % |",
              "| --- | --- | --- | --- | --- |"]
    for k, v in data["predictive"].items():
        seen = f"{v['observed']:.4g} ± {v['sd']:.3g}" if "observed" in v else "—"
        lines.append(f"| {k} | {seen} | {v['q05']:.4g} | {v['q50']:.4g} | {v['q95']:.4g} |")
    lines += ["", "Along the profile: `envelopes.csv` (5/50/95 % per bed cell)."]
    if resolution is not None:
        lines += ["", "## Resolution (at the starting optimum)", ""] + _resolution_lines(
            problem, resolution)
    lines += _budget_lines(budget)
    lines += ["", "![corner](corner.png) ![trace](trace.png)", "",
              "![predictive](predictive.png) ![envelopes](envelopes.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
    return data


def _write_envelopes_csv(pred: Predictive, path: Path) -> None:
    names = [f"{k}_{q}" for k in ENVELOPES for q in ("q05", "q50", "q95")]
    cols = [pred.envelopes[k][i] for k in ENVELOPES for i in range(3)]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["x_m"] + names)
        for j, x in enumerate(pred.x_cells_m):
            w.writerow([f"{x:.9g}"] + [f"{c[j]:.9g}" for c in cols])


def _corner_figure(problem, fit, unc, post, path):
    n = len(post.free)
    fig, axes = subplots(n, n, figsize=(2.4 * n + 0.6, 2.4 * n + 0.6), squeeze=False)
    x = post.flat
    for i in range(n):
        for j in range(n):
            ax = axes[i, j]
            if j > i:
                ax.set_visible(False)
                continue
            if i == j:
                ax.hist(x[:, i], bins=30, color="0.5")
                ax.axvline(fit.p[i], color="r", lw=1)
            else:
                ax.plot(x[:, j], x[:, i], ".", ms=2, alpha=0.4, color="k")
                ax.plot(fit.p[j], fit.p[i], "r+", ms=10)
                if np.all(np.isfinite(unc.covariance)):
                    _ellipse(ax, fit.p[[j, i]], unc.covariance[np.ix_([j, i], [j, i])])
            if i == n - 1:
                ax.set_xlabel(post.free[j], fontsize=7)
            if j == 0 and i > 0:
                ax.set_ylabel(post.free[i], fontsize=7)
            ax.tick_params(labelsize=6)
    fig.suptitle("posterior draws; red: optimum and Gauss–Newton 2σ ellipse", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _ellipse(ax, centre, cov):
    w, v = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 100)
    pts = centre[:, None] + 2 * v @ (np.sqrt(np.maximum(w, 0))[:, None] * np.stack(
        [np.cos(t), np.sin(t)]))
    ax.plot(pts[0], pts[1], "r-", lw=1)


def _trace_figure(post, path):
    n = len(post.free)
    fig, axes = subplots(n, 1, figsize=(7, 1.8 * n + 0.4), squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        for c in range(post.samples_p.shape[0]):
            ax.plot(post.samples_p[c, :, i], lw=0.7)
        ax.set_ylabel(post.free[i].split(".")[1], fontsize=7)
        ax.tick_params(labelsize=6)
    axes[-1, 0].set_xlabel("draw (after warm-up), one line per chain")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _predictive_figure(problem, pred, path):
    fig, ax = subplots(figsize=(6, max(2.5, 0.5 * len(problem.obs) + 1)))
    for k, o in enumerate(problem.obs):
        q = pred.observations[o.label]
        ax.plot([q["q05"] / o.value, q["q95"] / o.value], [k, k], "b-", lw=3, alpha=0.5,
                label="posterior predictive 5–95 %" if k == 0 else None)
        ax.plot(q["q50"] / o.value, k, "bo")
        ax.errorbar(1, k, xerr=o.sd / o.value, fmt="ks",
                    label="observed ± sd" if k == 0 else None)
    ax.set_yticks(range(len(problem.obs)), [o.label for o in problem.obs], fontsize=8)
    ax.set(xlabel="value / observed", title="posterior predictive vs observations")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _envelope_figure(pred, path):
    labels = {"peak_flow_height_m": "peak flow height (m)",
              "peak_velocity_mps": "peak velocity (m/s)", "erosion_depth_m": "erosion depth (m)"}
    fig, axes = subplots(len(ENVELOPES), 1, figsize=(7, 6.5))
    for ax, k in zip(axes, ENVELOPES, strict=True):
        q = pred.envelopes[k]
        ax.fill_between(pred.x_cells_m, q[0], q[2], color="C0", alpha=0.3, label="5–95 %")
        ax.plot(pred.x_cells_m, q[1], "C0-", lw=1, label="median")
        ax.set_ylabel(labels[k], fontsize=8)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("x (m)")
    fig.suptitle("posterior predictive along the profile", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_ensemble(problem: Problem, members, data: dict, hazard: dict, out: Path) -> None:
    """ensemble.json, hazard.csv, and the exceedance and along-profile figures."""
    write_json(data, out / "ensemble.json")
    x = np.asarray(problem.path.x_centres)
    with open(out / "hazard.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["x_m"] + list(hazard))
        for j in range(len(x)):
            w.writerow([f"{x[j]:.9g}"] + [f"{v[j]:.6g}" for v in hazard.values()])
    ex = data["runout_exceedance"]
    fig, ax = subplots(figsize=(5.5, 3.5))
    ax.step(ex["runout_m"], ex["p_exceed"], where="post")
    ax.set(xlabel="runout distance (m)", ylabel="P(runout > x)",
           title=f"runout exceedance ({data['n']} members)")
    fig.tight_layout()
    fig.savefig(out / "exceedance.png", dpi=110)
    fig, axes = subplots(3, 1, figsize=(7, 6.5))
    for ax, name in zip(axes, ("height_m", "velocity_mps", "erosion_m"), strict=True):
        for col, p in hazard.items():
            if col.startswith(f"p_{name}_gt_"):
                ax.plot(x, p, label=col.split("_gt_")[1])
        ax.set_ylabel(f"P({name} >)", fontsize=8)
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7, title="threshold", title_fontsize=7)
    axes[-1].set_xlabel("x (m)")
    fig.suptitle("probability of exceedance along the profile", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "hazard.png", dpi=110)
