"""What `jaxflow calibrate` and `jaxflow sensitivity` write."""

from __future__ import annotations

import json
from pathlib import Path as FsPath

import numpy as np

from jaxflow.report import subplots, write_json

from .fit import FitResult, Uncertainty
from .problem import OUTPUTS, Problem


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


def write_calibration(problem: Problem, fit: FitResult, unc: Uncertainty, sim_best: dict,
                      out: FsPath) -> None:
    data = calibration_dict(problem, fit, unc)
    data["simulated_at_optimum"] = sim_best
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

    lines = [f"# Back-analysis of {data['scene']}", ""]
    if data["reconstructed_profile"]:
        lines += ["The profile is a **reconstruction** from the thesis's text, not a survey "
                  "(see cases/README.md); the calibrated values hold for that profile.", ""]
    lines += [f"{fit.optimizer} from {len(fit.all_misfits)} starts, {fit.iterations} iterations, "
              f"{fit.time_s:.0f} s, gradients by {fit.gradient_mode} mode; "
              f"converged: {fit.converged}; misfit ½Σr² = {fit.misfit:.4g}.", "",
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
    lines += ["", "## Identifiability", ""] + [f"- {n}" for n in unc.notes]
    lines += ["", "![misfit](misfit_history.png) ![fit](fit.png) "
              "![correlation](correlation.png)", ""]
    (out / "report.md").write_text("\n".join(lines))


def write_sensitivity(problem: Problem, p, elast: np.ndarray, oat: np.ndarray, steps,
                      out: FsPath) -> None:
    names = list(problem.free)
    data = {"parameters": dict(zip(names, map(float, p), strict=True)), "outputs": list(OUTPUTS),
            "elasticities": {n: dict(zip(OUTPUTS, map(float, elast[:, i]), strict=True))
                             for i, n in enumerate(names)},
            "one_at_a_time_percent": {n: {f"{100 * s:+.0f}%": dict(zip(
                OUTPUTS, map(float, oat[i, j]), strict=True)) for j, s in enumerate(steps)}
                for i, n in enumerate(names)},
            "steps": list(steps)}
    write_json(data, out / "sensitivity.json")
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
    lines = ["# Sensitivity", "", "Elasticities d ln y / d ln p (autodiff) and the thesis's "
             "one-at-a-time study (§5.5, Fig. 5-7), % change of each output.", "",
             "| parameter | output | elasticity | " + " | ".join(f"{100 * s:+.0f}%" for s in steps)
             + " |", "| --- | --- | --- | " + " | ".join("---" for _ in steps) + " |"]
    for i, n in enumerate(names):
        for k, o in enumerate(OUTPUTS):
            lines.append(f"| {n} | {o} | {elast[k, i]:+.3f} | " +
                         " | ".join(f"{oat[i, j, k]:+.1f}" for j in range(len(steps))) + " |")
    lines += ["", "![sensitivity](sensitivity.png)", ""]
    (out / "sensitivity.md").write_text("\n".join(lines))


def load_observations_file(path: str) -> dict:
    """An observations JSON with the keys of summary.json: scalars as {value, sd},
    stations as lists of {x_m, value, sd}; validated by the scene schema on use."""
    try:
        data = json.loads(FsPath(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"--observations {path}: no such file") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"--observations {path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--observations {path}: expected a JSON object")
    return data
