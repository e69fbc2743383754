"""Back-analysis: gradients against finite differences, twin experiments, uncertainty,
identifiability, sensitivity, and the CLI."""

import copy
import csv
import dataclasses
import functools
import itertools
import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calibrate as cal
from jaxflow import scene as sc
from jaxflow.cli import main

# One worker runs this file (pytest-xdist's loadgroup): the twin's compiled programs are
# built once and shared by every test here.
pytestmark = pytest.mark.xdist_group("twin")


@functools.cache
def session_store():
    """The CLI's executable store in the test run's cache folder (tests/conftest.py),
    holding the twin problems' programs: `jaxflow calibrate`, `posterior` and
    `sensitivity` on the twin scene load them from it. (The store names its programs apart
    from a plain `jax.jit`'s, so it holds only its own.)"""
    from jaxflow.cli import _executable_store

    return _executable_store(quick_compile=True)


TWIN = Path(__file__).parent / "data" / "twin_small.toml"
TRUTH = np.array([23.0, 20.0, 500.0])  # alpha0 mean (deg), basal friction (deg), xi


def twin_scene(noise_seed=None, only=None, sd_scale=1.0):
    """The small scene with observations made by the model at TRUTH (optionally noisy, or
    restricted to the observation names in `only`)."""
    s = sc.load(TWIN)
    # its residuals' program is the twins' own (observations are inputs)
    prob = cal.Problem(s, store=session_store())
    sim = prob.simulated_from_residuals(prob.compiled["residuals"](prob.to_z(TRUTH)))
    rng = np.random.default_rng(noise_seed) if noise_seed is not None else None
    d = copy.deepcopy(s.data)
    d["observations"] = {k: [] for k in d["observations"]}
    for o, v in zip(prob.obs, sim, strict=True):
        if only and o.name not in only:
            continue
        sd = o.sd * sd_scale
        if rng is not None:
            v = v + sd * rng.standard_normal()
        if o.x_m is None:
            d["observations"][o.name] = {"value": float(v), "sd": sd}
        else:
            d["observations"][o.name].append({"x_m": o.x_m, "value": float(v), "sd": sd})
    return sc.Scene(sc.validate(d, "twin"), "twin", s.base_dir)


@pytest.fixture(scope="module")
def twin_problem():
    return cal.Problem(twin_scene(), store=session_store())


@pytest.mark.slow
def test_derivatives_match_finite_differences(twin_problem):
    """Through a run with the rolling law and entrainment (alpha0 mean, basal friction and
    xi free): every column of the forward-mode residual Jacobian against central
    differences of the residuals, and the reverse-mode gradient of the misfit against the
    forward mode's J^T r - the programs Levenberg-Marquardt and L-BFGS run."""
    z = twin_problem.to_z(TRUTH * np.array([1.2, 0.85, 1.3]))
    res, f = twin_problem.compiled["residuals"], twin_problem.compiled["misfit"]
    r, jac = twin_problem.compiled["residuals_and_jacobian"](z)
    assert np.all(np.any(np.abs(np.asarray(jac)) > 0, axis=0))  # every parameter acts
    g_fwd = jac.T @ r
    g_rev = twin_problem.compiled["value_and_grad"](z)[1]
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-8)
    for i in range(3):
        h = 1e-5
        e = jnp.zeros(3).at[i].set(h)
        fd = (res(z + e) - res(z - e)) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-3, atol=1e-6 * float(jnp.max(
            jnp.abs(jac))))
        fd_misfit = (f(z + e) - f(z - e)) / (2 * h)
        assert float(g_fwd[i]) == pytest.approx(float(fd_misfit), rel=1e-3)


@pytest.mark.slow
def test_jacobian_without_free_law_keys_holds_the_law_fixed(twin_problem):
    """With only basal keys free, the rate table is prepared once and carries no tangent
    (`calibrate.problem.LAW_KEYS`); the Jacobian is the same as those keys' columns with the
    alpha0 mean free as well."""
    assert cal.problem.LAW_KEYS == {"entrainment.alpha0_mean_deg", "entrainment.alpha0_sd_rad",
                                    "entrainment.d50_mm", "entrainment.particle_density_kgm3"}
    p = TRUTH * np.array([1.2, 0.85, 1.3])
    scene = twin_problem.scene.with_overrides([f"entrainment.alpha0_mean_deg={float(p[0])!r}"])
    basal = cal.Problem(scene, ("basal.friction_deg", "basal.turbulence_ms2"))
    z = twin_problem.to_z(p)
    r3, j3 = twin_problem.compiled["residuals_and_jacobian"](z)
    r2, j2 = basal.compiled["residuals_and_jacobian"](jnp.asarray(z[1:]))
    np.testing.assert_allclose(r2, r3, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(j2, np.asarray(j3)[:, 1:], rtol=1e-10, atol=1e-12)


def test_problem_programs_through_the_executable_store(monkeypatch, twin_problem):
    """`Problem(store=)` (the CLI's, and this file's twin problems'): the residuals and their
    forward-mode Jacobian are those of a problem without a store to the bit; a new problem
    on the same scene loads them from the store without compiling, and so does one on the
    scene with other observed values (a noisy twin); a copy that observed other values
    shares them."""
    from jaxflow._compiled import ExecutableStore

    plain = cal.Problem(twin_problem.scene)
    z = twin_problem.to_z(TRUTH * 1.05)
    want = [np.asarray(a) for a in plain.residuals_and_jacobian(z)]
    same = lambda got: all(np.array_equal(np.asarray(a), b) for a, b in zip(got, want,
                                                                            strict=True))
    assert same(twin_problem.residuals_and_jacobian(z))
    store = twin_problem.store
    assert len(list(store.directory.glob("*.bin"))) >= 2  # the Jacobian's, the rate table's

    loader = cal.Problem(twin_problem.scene, store=ExecutableStore(store.directory,
                                                                   quick_compile=True))
    monkeypatch.setattr(loader.store, "_compile", lambda *a: pytest.fail("compiled, not loaded"))
    assert same(loader.residuals_and_jacobian(z))
    noisy = cal.Problem(twin_scene(noise_seed=3), store=loader.store)
    assert [o.value for o in noisy.obs] != [o.value for o in loader.obs]
    for a, b in zip(noisy.residuals_and_jacobian(z), plain.with_values(
            [o.value for o in noisy.obs]).residuals_and_jacobian(z), strict=True):
        np.testing.assert_array_equal(a, b)
    monkeypatch.undo()
    values = [o.value * 1.1 for o in loader.obs]
    np.testing.assert_array_equal(loader.with_values(values).compiled["residuals"](z),
                                  plain.with_values(values).compiled["residuals"](z))


def test_a_problem_in_float32_is_refused_by_name():
    """The tangents need float64 (docs/hard_cases.md, Precision): a Problem made without
    it raises, naming the switch, rather than fit on NaN or rounding-noise Jacobians."""
    with jax.enable_x64(False), pytest.raises(RuntimeError, match="jax_enable_x64"):
        cal.Problem(sc.load(TWIN))


def test_bounds_transform_round_trip(twin_problem):
    for p in (TRUTH, TRUTH * 0.7, TRUTH * 1.3):
        np.testing.assert_allclose(twin_problem.to_p(twin_problem.to_z(p)), p, rtol=1e-9)
    lo = np.array([b[0] for b in twin_problem.bounds.values()])
    hi = np.array([b[1] for b in twin_problem.bounds.values()])
    extreme = np.asarray(twin_problem.to_p(jnp.array([-40.0, 40.0, 40.0])))
    assert np.all(extreme >= lo * (1 - 1e-12)) and np.all(extreme <= hi * (1 + 1e-12))


@pytest.mark.slow
def test_twin_experiment_recovers_parameters(twin_problem):
    start = TRUTH * np.array([1.3, 0.7, 1.3])
    f = cal.fit(twin_problem, optimizer="lbfgs", starts=1, start_p=start, max_iter=30)
    np.testing.assert_allclose(f.p, TRUTH, rtol=0.02)
    assert f.misfit < 1e-6 and f.history[-1] < f.history[0]


@pytest.mark.slow
def test_levenberg_marquardt_twin(twin_problem):
    """Gauss-Newton steps on a zero-residual twin converge fast (measured: 7 iterations to
    1e-10 relative error, against L-BFGS's 18 to 2 %)."""
    start = TRUTH * np.array([1.3, 0.7, 1.3])
    f = cal.fit(twin_problem, optimizer="lm", starts=1, start_p=start, max_iter=12)
    np.testing.assert_allclose(f.p, TRUTH, rtol=1e-6)
    assert f.converged and f.iterations <= 10 and f.gradient_mode == "forward"
    assert all(b <= a for a, b in zip(f.history, f.history[1:]))  # LM only accepts descent


@pytest.mark.slow
def test_gauss_newton_information_is_the_hessian_at_an_exact_fit(twin_problem):
    """With exact (model-made) observations the residuals vanish at the truth, so J^T J is
    the Hessian of the misfit there: the Laplace covariance is its inverse. The Hessian by
    central second differences of the compiled misfit (independent of autodiff)."""
    misfit_p = lambda q: float(twin_problem.compiled["misfit"](twin_problem.to_z(q)))
    h = 1e-5 * TRUTH
    hess = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            ei, ej = np.eye(3)[i] * h[i], np.eye(3)[j] * h[j]
            hess[i, j] = (misfit_p(TRUTH + ei + ej) - misfit_p(TRUTH + ei - ej)
                          - misfit_p(TRUTH - ei + ej) + misfit_p(TRUTH - ei - ej)) / (4 * h[i] * h[j])
    unc = cal.laplace(twin_problem, TRUTH)
    np.testing.assert_allclose(np.linalg.inv(unc.covariance), hess, rtol=1e-4,
                               atol=1e-6 * np.abs(hess).max())
    assert unc.identifiable and np.all(unc.standard_errors > 0)

    # A second start that ends far away (in standard errors) at a misfit as good is a
    # competing minimum: the local covariance cannot show it, the note must.
    jac = twin_problem.jacobian_p(TRUTH)[1]
    far = TRUTH + 10 * unc.standard_errors * np.array([1, -1, 1])

    def fitted(misfits):
        return cal.FitResult(p=TRUTH, misfit=0.0, residuals=np.zeros(4), history=[0.0],
                             all_misfits=misfits, starts_p=np.stack([TRUTH, TRUTH]),
                             ends_p=np.stack([TRUTH, far]), iterations=1, converged=True,
                             time_s=0.0, gradient_mode="forward", optimizer="lm", jacobian=jac)
    two = cal.laplace(twin_problem, TRUTH, fit=fitted([0.0, 0.5]))
    assert not two.identifiable and any("competing minimum" in n for n in two.notes)
    assert cal.laplace(twin_problem, TRUTH, fit=fitted([0.0, 50.0])).identifiable


@pytest.mark.slow
def test_misleading_jacobian_is_caught_by_the_linearity_check(twin_problem):
    """laplace runs the model one standard error either side: a Jacobian 10x too steep (as an
    AD slope on a rough output can be; a noisy Zymoetz twin, docs/calibration.md) gives errors
    the model's misfit does not bear out, and the result is not called identifiable."""
    jac = twin_problem.jacobian_p(TRUTH)[1]
    good = cal.laplace(twin_problem, TRUTH, jac)
    assert good.identifiable and not any("quadratic" in n for n in good.notes)
    bad = cal.laplace(twin_problem, TRUTH, 10 * jac)
    assert not bad.identifiable
    assert any("far from the Gauss-Newton quadratic" in n for n in bad.notes)


@pytest.fixture(scope="module")
def runout_only_laplace():
    """Only the runout observed (and a front-velocity station the front never reaches),
    friction and xi free: one observation that responds for two parameters."""
    s = twin_scene(only={"runout_distance_m"})
    d = copy.deepcopy(s.data)
    d["observations"]["front_velocity_mps"] = [{"x_m": 880.0, "value": 1.0, "sd": 1.0}]
    prob = cal.Problem(sc.Scene(sc.validate(d, "twin"), "twin", s.base_dir),
                       free=["basal.friction_deg", "basal.turbulence_ms2"])
    return cal.laplace(prob, TRUTH[1:])


def test_unidentifiable_case_is_reported(runout_only_laplace):
    """The covariance says that one informative observation cannot pin two parameters."""
    assert not runout_only_laplace.identifiable
    assert any("cannot pin" in n for n in runout_only_laplace.notes)


def test_saturated_observation_is_named(runout_only_laplace):
    """A station the front never reaches responds to no parameter: the note names it and it
    does not count towards pinning the parameters (as Faucon's erosion depth at the layer's
    full thickness did; docs/calibration.md)."""
    notes = runout_only_laplace.notes
    assert any("front_velocity_mps@x=880" in n and "respond" in n for n in notes)
    assert any("1 informative" in n for n in notes) and not runout_only_laplace.identifiable


def test_blown_up_tangent_gives_no_covariance(twin_problem):
    """A blown-up tangent (Yigong's Jacobian was 1e116-1e166 before the near-rest fix of the
    energy form, docs/hard_cases.md): no standard errors."""
    jac = np.full((len(twin_problem.obs), 3), 1e120)
    unc = cal.laplace(twin_problem, TRUTH, jac)
    assert not unc.identifiable and np.all(np.isinf(unc.standard_errors))
    assert any("not usable" in n for n in unc.notes)
    assert not any("cannot pin" in n for n in unc.notes)  # no combination from a zeroed J
    unc = cal.laplace(twin_problem, TRUTH, np.full_like(jac, np.nan))
    assert not unc.identifiable and any("not usable" in n for n in unc.notes)


def test_adam_reduces_misfit(twin_problem):
    f = cal.fit(twin_problem, optimizer="adam", starts=2, start_p=TRUTH * 1.2, max_iter=2,
                learning_rate=0.05)
    assert f.history[-1] < f.history[0]
    assert len(f.all_misfits) == 2


def test_elasticities_agree_with_small_one_at_a_time_steps(twin_problem):
    e = cal.elasticities(twin_problem, TRUTH)
    oat = cal.one_at_a_time(twin_problem, TRUTH, steps=(-0.005, 0.005))
    central = (oat[:, 1, :] - oat[:, 0, :]) / (2 * 0.5)  # % per % -> elasticity
    # Runout and max front velocity agree. The final volume's elasticity w.r.t. basal
    # friction does not (-0.36 by steps, -0.28 by autodiff): entrainment still has discrete
    # events (layer exhaustion, the held rate of each entrainment step) that a +-0.5 % step
    # crosses - a known limitation, docs/calibration.md.
    for k in (0, 2):
        np.testing.assert_allclose(central[:, k], e[k], rtol=0.05, atol=0.02)


def test_bad_free_key_and_missing_observations(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["calibrate", str(TWIN), "--out", str(out), "--free", "source.n_slices"]) == 2
    assert "not a continuous model parameter" in capsys.readouterr().err
    bad = tmp_path / "obs.json"
    bad.write_text(json.dumps({"runout_distance_m": {"value": 100.0}}))
    assert main(["calibrate", str(TWIN), "--out", str(out), "--observations", str(bad)]) == 2
    assert "missing key 'sd'" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_calibrate_cli_writes_report(tmp_path):
    obs = tmp_path / "obs.json"
    s = twin_scene()
    obs.write_text(json.dumps({k: v for k, v in s.data["observations"].items() if v}))
    out = tmp_path / "cal"
    assert main(["calibrate", str(TWIN), "--out", str(out), "--observations", str(obs),
                 "--starts", "1", "--max-iter", "3"]) == 0
    c = json.loads((out / "calibration.json").read_text())
    for k in ("parameters", "standard_errors", "correlation", "misfit", "residuals", "history"):
        assert k in c
    assert set(c["parameters"]) == set(cal.DEFAULT_FREE)
    assert (out / "report.md").read_text().startswith("# Back-analysis")
    # the resolution check at twice the slices, in the json and the report
    res = c["resolution"]
    assert (res["n_slices"], res["finer_n_slices"]) == (8, 16)
    assert set(res["shifts_sd"]) == set(c["residuals"])
    assert res["misfit"] == pytest.approx(c["misfit"], rel=1e-12)
    assert res["holds"] == (max(map(abs, res["shifts_sd"].values())) <= res["tolerance_sd"])
    assert "## Resolution" in (out / "report.md").read_text()
    assert c["step_budget"] == {"max_steps": s.config().step_budget, "notes": []}
    assert "## Step budget" not in (out / "report.md").read_text()  # (not raised)
    for png in ("misfit_history", "fit", "correlation"):
        assert (out / f"{png}.png").exists()
    sens = tmp_path / "sens"
    assert main(["sensitivity", str(TWIN), "--out", str(sens)]) == 0
    d = json.loads((sens / "sensitivity.json").read_text())
    assert set(d["central_differences"]) == {"±0.1%", "±1%"}
    # The runout is smooth at both scales (autodiff within 10 % of both checks); the rougher
    # outputs' disagreements are listed, in the report too, never silently.
    for name, row in d["elasticities"].items():
        for cd in d["central_differences"].values():
            assert cd[name]["runout_distance_m"] == pytest.approx(
                row["runout_distance_m"], rel=0.1, abs=0.01)
    assert not any("runout_distance_m" in f for f in d["rough"])
    assert set(d["slope_breaks_crossed"]) == set(d["elasticities"])  # per parameter and step
    for f in d["rough"]:  # a slope break is named only for the outputs the stop sets
        assert "slope break" not in f or f.split(" ")[2] in ("runout_distance_m",
                                                             "final_volume_m3")
    report = (sens / "sensitivity.md").read_text()
    assert (f"{len(d['rough'])} of 36 checks disagree" if d["rough"]  # (11 measured)
            else "Every autodiff elasticity agrees") in report
    assert report.count("⚠ |") == len(d["rough"])  # one mark per flagged table cell


def test_resolution_check_is_the_problem_at_finer_slices():
    """The check's residuals are those of the same problem built at 2 N slices; its shifts
    are their difference from the given ones, in observation sds; a graded source's end
    share shrinks by 2^2 at 2 N (the 1/N^2 rule), and a grading the finer count cannot
    take is a clear error."""
    from calibrate.resolution import (TOLERANCE_SD, finer_problem, ran_out_of_steps,
                                      resolution_check)

    s = twin_scene()
    prob = cal.Problem(s, store=session_store())
    r = np.asarray(prob.compiled["residuals"](prob.to_z(TRUTH)))
    check = resolution_check(prob, TRUTH, r)
    fine = cal.Problem(s.with_overrides(["source.n_slices=16"]), store=session_store())
    r16 = np.asarray(fine.compiled["residuals"](fine.to_z(TRUTH)))
    np.testing.assert_allclose(check.residuals_finer, r16, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(check.shifts_sd, r16 - r, atol=1e-10)
    assert not check.ran_out_of_steps
    # the small scene's runs are smooth: a relative change of 1e-9 moves them linearly
    assert check.reproducible and 0 < check.perturbed_sd < 1e-5
    assert 0 < check.perturbed_sd_finer < 1e-5
    from calibrate.resolution import _notes  # a chaotic finer run (as Tsing Shan's at 120)
    chaotic = dataclasses.replace(check, perturbed_sd_finer=0.3)
    assert not chaotic.holds and any("amplifies perturbations" in n
                                     for n in _notes(prob, chaotic))
    assert check.holds == bool(np.all(np.abs(r16 - r) <= TOLERANCE_SD))
    assert bool(check.notes) != check.holds  # a note exactly where something moved
    moved = dataclasses.replace(check, residuals_finer=check.residuals_finer + 1.0)
    # equal slices: a fit that moves gets the grading advised, 1/8^2 of the source
    assert any("end_fraction=0.015625" in n for n in _notes(prob, moved))
    graded = cal.Problem(s.with_overrides(["source.end_fraction=0.1"]))
    finer = finer_problem(graded, 2)
    assert finer.scene.data["source"]["end_fraction"] == pytest.approx(0.025)
    assert finer.config.step_budget == 4 * graded.config.step_budget
    assert finer_problem(prob, 2).config.step_budget == 2 * prob.config.step_budget
    assert not any("end_fraction=" in n for n in _notes(graded, moved))
    # a fit whose own run ran out of its step budget matched an unfinished run: said so
    assert not check.ran_out_of_steps_at_n and not ran_out_of_steps(prob, TRUTH)
    short = cal.Problem(s.with_overrides(["numerics.max_steps=50", "numerics.n_saves=2"]))
    cut = resolution_check(short, TRUTH, r)
    assert cut.ran_out_of_steps_at_n and cut.ran_out_of_steps and not cut.holds
    assert any("fit matched an unfinished run" in n for n in cut.notes)
    assert ran_out_of_steps(short, TRUTH)
    one = cal.Problem(s.with_overrides(["source.n_slices=1", "source.end_fraction=1"]))
    with pytest.raises(sc.SceneError, match="resolution check at 2 slices.*cannot be graded"):
        finer_problem(one, 2)


def test_a_fit_gets_a_step_budget_its_start_fits_in():
    """The CLI's fits run with a budget of at least twice the steps their start takes,
    doubled while the start's run runs out; a budget that holds that is kept as it is."""
    from calibrate.resolution import BUDGET_MARGIN, _flagged_runs, ran_out_of_steps
    from calibrate.resolution import with_budget_for

    s = twin_scene()
    prob = cal.Problem(s, store=session_store())
    same, note = with_budget_for(prob, TRUTH)
    assert same is prob and note is None
    short = cal.Problem(s.with_overrides(["numerics.max_steps=50", "numerics.n_saves=2"]))
    assert ran_out_of_steps(short, TRUTH)
    raised, note = with_budget_for(short, TRUTH)
    steps = int(_flagged_runs(raised)(raised.to_z(TRUTH))[2])
    assert not ran_out_of_steps(raised, TRUTH) and "raised from 50 to" in note
    assert raised.config.step_budget == BUDGET_MARGIN * steps


def test_a_fit_whose_optimum_runs_out_of_steps_continues_on_a_raised_budget():
    """Where the run at a fit's optimum runs out of steps, the budget is raised for that
    run and the fit continues from the optimum; one whose run finishes is left alone."""
    from calibrate.resolution import BUDGET_MARGIN, _flagged_runs, ran_out_of_steps
    from calibrate.resolution import refit_until_finished

    short = cal.Problem(twin_scene().with_overrides(["numerics.max_steps=50",
                                                     "numerics.n_saves=2"]))
    first = cal.FitResult(p=TRUTH, misfit=1.0, residuals=np.zeros(len(short.obs)),
                          history=[2.0, 1.0], all_misfits=[1.0], starts_p=TRUTH[None],
                          ends_p=TRUTH[None], iterations=1, converged=False, time_s=0.5,
                          gradient_mode="forward", optimizer="lm")
    budgets = []

    def refit(problem, p):  # a fit that stays at p, as a converged one would
        budgets.append(problem.config.step_budget)
        return dataclasses.replace(first, p=np.asarray(p), history=[0.5], iterations=2,
                                   time_s=1.0)

    problem, result, notes = refit_until_finished(short, first, refit)
    steps = int(_flagged_runs(problem)(problem.to_z(TRUTH))[2])
    assert budgets == [BUDGET_MARGIN * steps] == [problem.config.step_budget]
    assert not ran_out_of_steps(problem, result.p)
    assert (result.iterations, result.time_s, result.history) == (3, 1.5, [2.0, 1.0, 0.5])
    assert len(notes) == 1 and f"ran out of its 50 steps: the step budget was raised to " \
        f"{BUDGET_MARGIN * steps}" in notes[0]
    assert refit_until_finished(problem, result, refit) == (problem, result, [])


def test_sensitivity_report_offers_the_smooth_settings_for_unexplained_main_flags(
        twin_problem, tmp_path):
    """A flagged runout, final volume or max front speed that no slope break explains
    brings `fit.SMOOTH_SETTINGS` into sensitivity.md and .json; a flag the profile's slope
    break explains does not, nor does a scene that already runs with all three; one with
    fewer Newton steps than they set still gets them."""
    from calibrate.fit import SMOOTH_SETTINGS, SMOOTHNESS_STEPS, SlopeBreak
    from calibrate.problem import OUTPUTS
    from calibrate.report import write_sensitivity

    n_out, n_par = len(OUTPUTS), len(twin_problem.free)
    elast = np.ones((n_out, n_par))
    oat = np.zeros((n_par, 4, n_out))
    runout = OUTPUTS.index("runout_distance_m")

    def report(problem, central, breaks, name):
        out = tmp_path / name
        out.mkdir()
        write_sensitivity(problem, problem.p_scene, elast, central, oat,
                          (-0.2, -0.1, 0.1, 0.2), out, breaks)
        return (json.loads((out / "sensitivity.json").read_text())["smoother_settings"],
                (out / "sensitivity.md").read_text())

    central = np.ones((len(SMOOTHNESS_STEPS), n_out, n_par))
    central[1, runout, 1] = 2.0  # the runout's ±1 % check in the second parameter
    settings, md = report(twin_problem, central, None, "unexplained")
    assert settings == list(SMOOTH_SETTINGS)
    assert all(f"--set '{o}'" in md for o in SMOOTH_SETTINGS)
    breaks = [[[] for _ in range(n_par)] for _ in SMOOTHNESS_STEPS]
    breaks[1][1] = [SlopeBreak(100.0, 30.0, 25.0)]
    settings, md = report(twin_problem, central, breaks, "slope_break")
    assert settings is None and "smoother forward map" not in md
    smooth = cal.Problem(twin_problem.scene.with_overrides(list(SMOOTH_SETTINGS)))
    settings, _ = report(smooth, central, None, "already_smooth")
    assert settings is None
    fewer = [o for o in SMOOTH_SETTINGS if "implicit_newton" not in o]
    one_step = cal.Problem(twin_problem.scene.with_overrides([*fewer,
                                                              "numerics.implicit_newton=1"]))
    settings, _ = report(one_step, central, None, "one_newton_step")
    assert settings == list(SMOOTH_SETTINGS)


def test_slope_breaks_are_the_vertices_where_the_slope_changes():
    t30 = math.tan(math.radians(30))
    x, z = [0.0, 100.0, 200.0, 300.0], [300.0, 200.0, 200 - 100 * t30, 200 - 200 * t30]
    (b,) = cal.slope_breaks(x, z)  # 45 deg, then 30 deg twice: one break
    assert (b.x_m, round(b.above_deg, 9), round(b.below_deg, 9)) == (100.0, 45.0, 30.0)
    end = cal.slope_breaks(x, z, extend_m=50.0)[-1]  # the flat run-out appended
    assert (end.x_m, round(end.above_deg, 9), end.below_deg) == (300.0, 30.0, 0.0)


def test_rough_elasticities_flags_only_real_disagreements():
    elast = np.array([[1.0, 0.005], [-0.5, 2.0]])  # (outputs, params)
    central = np.array([[[1.05, -0.004], [-0.5, 2.5]],  # 5 %; both below the floor; 0; 20 %
                        [[0.8, 0.005], [0.5, 2.0]]])  # 20 %; equal; sign change; equal
    rough = cal.rough_elasticities(elast, central)
    assert rough.tolist() == [[[False, False], [False, True]], [[True, False], [True, False]]]


def test_log_posterior_gradient_matches_central_differences(twin_problem):
    """The log-posterior (misfit as likelihood, a normal prior on phi_b, uniform elsewhere,
    the transform's log-Jacobian) and its gradient through the sampler's callback: against
    central differences of its value, and the same under vmap (the sampler's chains) as
    point by point."""
    from calibrate import posterior as po
    from jaxflow.distributions import Distribution

    lp = po.log_posterior(twin_problem,
                          {"basal.friction_deg": Distribution("normal", (20., 3.))})
    observed = twin_problem.observed
    value_and_grad = jax.jit(jax.value_and_grad(lp))
    z = twin_problem.to_z(TRUTH * np.array([1.1, 0.9, 1.2]))
    v, g = value_and_grad(z, observed)
    assert np.isfinite(v) and np.all(np.isfinite(g)) and np.all(np.asarray(g) != 0)
    f = jax.jit(lp)
    for i in range(3):
        e = jnp.zeros(3).at[i].set(1e-5)
        fd = (f(z + e, observed) - f(z - e, observed)) / 2e-5
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-3)
    zs = jnp.stack([z, z + 0.05])
    vs, gs = jax.jit(jax.vmap(value_and_grad, in_axes=(0, None)))(zs, observed)
    np.testing.assert_allclose(vs[0], v, rtol=1e-12)
    np.testing.assert_allclose(gs[0], g, rtol=1e-12)
    np.testing.assert_allclose(vs[1], value_and_grad(zs[1], observed)[0], rtol=1e-12)


@pytest.mark.slow
def test_posterior_cli_writes_report(tmp_path, capsys, twin_problem):
    """`jaxflow posterior` on the twin scene with a tiny chain: every output the issue asks
    for, with its keys; refusals before anything runs."""
    obs = tmp_path / "obs.json"
    s = twin_scene()
    obs.write_text(json.dumps({k: v for k, v in s.data["observations"].items() if v}))
    out = tmp_path / "post"
    base = ["posterior", str(TWIN), "--out", str(out), "--observations", str(obs)]
    assert main(base + ["--prior", "entrainment.nope=normal(1,1)"]) == 2
    assert "entrainment.nope: not a free key" in capsys.readouterr().err
    assert main(base + ["--prior", "basal.friction_deg=normal(20,-1)"]) == 2
    assert "basal.friction_deg" in capsys.readouterr().err
    assert main(base + ["--chains", "1"]) == 2
    assert "--chains must be >= 2" in capsys.readouterr().err
    assert not out.exists()
    from calibrate.posterior import sample
    with pytest.raises(ValueError, match="--metric gauss-newton: the Gauss-Newton covariance"):
        sample(twin_problem, twin_problem.p_scene, None, metric="gauss-newton")
    with pytest.raises(ValueError, match="--sampler: 'hmc' is not one of"):
        sample(twin_problem, twin_problem.p_scene, None, sampler="hmc")
    solver = sample(twin_problem, TRUTH, None, chains=2, warmup=10, draws=4,
                    max_tree_depth=1, sampler="solver")  # every gradient through the solver
    assert solver.samples_p.shape == (2, 4, 3) and solver.runs == 0 and solver.points > 0
    assert solver.chains.exact_acceptance is None and np.all(np.isfinite(solver.samples_p))
    assert main(base + ["--chains", "2", "--warmup", "50", "--samples", "4", "--max-iter", "2",
                        "--max-tree-depth", "1", "--predictive-draws", "2",
                        "--metric", "gauss-newton",
                        "--prior", "basal.friction_deg=normal(20,3)"]) == 0
    d = json.loads((out / "posterior.json").read_text())
    assert d["metric"] == "gauss-newton" and d["sampler"] == "surrogate"
    assert d["forward_runs"] > 0 and d["surrogate"]["design_points"] >= 7
    assert d["step_budget"]["notes"] == [] and d["step_budget"]["max_steps"] > 0
    assert all(0 <= a <= 1 for a in d["exact_acceptance_per_chain"])
    for k in ("summary", "samples", "predictive", "divergences", "time_s"):
        assert k in d
    assert set(d["summary"]) == set(cal.DEFAULT_FREE)
    for v in d["summary"].values():
        assert set(v) >= {"mean", "sd", "q05", "q50", "q95", "rhat", "ess"}
    assert all(len(v) == 8 for v in d["samples"].values())
    assert d["priors"]["basal.friction_deg"] == "normal(20, 3)"
    assert {"runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
            "max_erosion_depth_m", "front_velocity_mps@x=80"} <= set(d["predictive"])
    for q in d["predictive"].values():
        assert q["q05"] <= q["q50"] <= q["q95"]
    assert d["predictive"]["runout_distance_m"]["sd"] == 10.0  # the observation's entry
    assert d["predictive_unfinished_draws"] == 0 and not d["resolution"]["ran_out_of_steps"]
    report = (out / "report.md").read_text()
    assert report.startswith("# Posterior") and "R-hat" in report
    assert d["resolution"]["finer_n_slices"] == 2 * d["resolution"]["n_slices"]
    assert "## Resolution (at the starting optimum)" in report
    assert d["pinned"][0].startswith("The observations pin") and len(d["pinned"]) == 4
    assert np.asarray(d["correlation"]).shape == (3, 3) and "Posterior correlation" in report
    for png in ("corner", "trace", "predictive", "envelopes"):
        assert (out / f"{png}.png").exists()
    rows = (out / "envelopes.csv").read_text().splitlines()
    assert rows[0].startswith("x_m,peak_flow_height_m_q05")
    assert len(rows) - 1 == twin_problem.path.x_centres.shape[0]


class _LeastSquares(cal.Problem):
    """A small least-squares problem standing in for a scene's (identity transform, no
    scene: `__init__` sets only what fit reads): the optimisers meet a known minimum
    without a runout in the way."""

    compiled = None  # set per instance below (a Problem computes its own)

    def __init__(self, residuals, n):  # (Problem.__init__ would build a scene's maps)
        self.free = tuple(f"p{i}" for i in range(n))
        self.bounds = {k: (-10.0, 10.0) for k in self.free}
        self.store = None  # (no executable store: nothing compiled ahead)
        self.residuals = residuals
        misfit = lambda z: 0.5 * jnp.sum(residuals(z) ** 2)

        def r_and_j(z):
            return residuals(z), jax.jacfwd(residuals)(z)

        self.compiled = {"misfit": jax.jit(misfit), "value_and_grad": jax.jit(
            jax.value_and_grad(misfit)), "residuals": jax.jit(residuals),
            "residuals_and_jacobian": jax.jit(r_and_j)}

    def to_z(self, p):
        return jnp.asarray(p, dtype=float)

    def to_p(self, z):
        return z

    def dp_dz(self, z):
        return jnp.ones_like(z)

    def p_and_dp_dz(self, zs):
        return np.asarray(zs), np.ones_like(np.asarray(zs))

    def jacobian_p(self, p):
        r, j = self.compiled["residuals_and_jacobian"](jnp.asarray(p, dtype=float))
        return np.asarray(r), np.asarray(j)


LEAST_SQUARES = {
    # Rosenbrock as residuals: a curved valley (minimum (1, 1), misfit 0)
    "rosenbrock": (lambda z: jnp.stack([10 * (z[1] - z[0] ** 2), 1 - z[0]]), [-1.2, 1.0]),
    # an exponential fit with a non-zero residual at the optimum (y from 2 e^{-0.5 t} + noise)
    "exponential": (lambda z: z[0] * jnp.exp(-z[1] * jnp.linspace(0, 4, 9))
                    - jnp.asarray([2.05, 1.52, 1.21, 0.93, 0.75, 0.55, 0.47, 0.33, 0.29]),
                    [1.0, 1.0]),
}


@pytest.mark.parametrize("name", list(LEAST_SQUARES))
@pytest.mark.parametrize("optimizer", ["lm", "lbfgs"])
def test_optimizers_reach_scipys_least_squares_minimum(name, optimizer):
    from scipy.optimize import least_squares

    res, start = LEAST_SQUARES[name]
    ref = least_squares(lambda z: np.asarray(res(jnp.asarray(z))), start, xtol=1e-14,
                        ftol=1e-14, gtol=1e-14)
    prob = _LeastSquares(res, 2)
    f = cal.fit(prob, optimizer=optimizer, starts=1, start_p=np.asarray(start),
                max_iter=200 if optimizer == "lbfgs" else 60, gtol=1e-10, ftol=0.0)
    np.testing.assert_allclose(f.p, ref.x, rtol=1e-4, atol=1e-6)
    assert f.misfit == pytest.approx(ref.cost, rel=1e-6, abs=1e-12)
    if optimizer == "lm":
        assert all(b <= a for a, b in zip(f.history, f.history[1:]))  # only descent accepted


def test_a_fit_whose_tangent_blew_up_is_not_called_converged():
    """Where the residuals' Jacobian exceeds TANGENT_LIMIT sds per unit relative change (a
    tangent that blew up, as on Tsing Shan at 120 slices, docs/hard_cases.md), LM stops
    because its steps vanish, which is no minimum: the fit says it did not converge. The
    same residuals with a physical slope converge."""
    from calibrate.fit import TANGENT_LIMIT, largest_relative_slope

    for scale, converges in ((1e3, True), (1e12, False)):
        res = lambda z, a=scale: jnp.stack([a * (z[0] - 1.0) + 1.0, z[1] - 1.0])
        f = cal.fit(_LeastSquares(res, 2), optimizer="lm", starts=1,
                    start_p=np.array([2.0, 0.0]), max_iter=30)
        assert (largest_relative_slope(f.jacobian, f.p) <= TANGENT_LIMIT) == converges
        assert f.converged == converges
    assert largest_relative_slope(np.array([[np.nan, 0.0]]), np.ones(2)) == np.inf


def test_map_on_cores_keeps_the_order_and_refuses_no_threads():
    import time

    from jaxflow._cores import map_on_cores

    late_first = lambda x: (time.sleep(0.01 * (5 - x)), x * x)[1]  # the first ends last
    assert list(map_on_cores(late_first, range(5), threads=3)) == [0, 1, 4, 9, 16]
    with pytest.raises(ValueError, match="threads must be >= 1"):
        list(map_on_cores(abs, [1, 2], threads=0))


@pytest.mark.slow
def test_ensemble_cli_reproducible_monotone_and_exact_without_variation(tmp_path, capsys,
                                                                        monkeypatch):
    """`jaxflow ensemble` on the twin scene: the same quantiles for the same seed whether the
    members run one at a time (on one thread, or side by side on one per core), vmapped
    two at a time, or in two processes of JAX's
    multi-process runtime with two devices each; exceedance probabilities that fall
    with the threshold and the runout; and members all at the scene's values (a posterior
    file of identical draws) identical to `jaxflow run`."""
    # the default free keys, in their order: the members' program is the posterior
    # predictive's (test_posterior_cli_writes_report), compiled once for both
    base = ["ensemble", str(TWIN), "--n", "4", "--seed", "3",
            "--vary", "entrainment.alpha0_mean_deg=normal(23,1)",
            "--vary", "basal.friction_deg=normal(20,1.5)",
            "--vary", "basal.turbulence_ms2=lognormal(500,0.2)"]
    runs = {}
    for batch in ("1", "2"):
        out = tmp_path / f"e{batch}"
        assert main(base + ["--out", str(out), "--batch", batch]) == 0
        runs[batch] = json.loads((out / "ensemble.json").read_text())
    assert main(base + ["--out", str(tmp_path / "e1t"), "--threads", "1"]) == 0
    single = json.loads((tmp_path / "e1t" / "ensemble.json").read_text())
    from jaxflow._cores import available_cores
    assert (single["threads"], runs["1"]["threads"]) == (1, available_cores())
    assert single["members"] == runs["1"]["members"]  # the threads change nothing
    # two processes of JAX's multi-process runtime, each sharding its batch of two over two
    # (forced host) devices
    out = tmp_path / "e2proc"
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")
           + " --xla_force_host_platform_device_count=2"}
    with socket.socket() as free:
        free.bind(("localhost", 0))
        port = free.getsockname()[1]
    procs = [subprocess.Popen(
        [sys.executable, "-m", "jaxflow.cli", *base, "--out", str(out), "--batch", "2",
         "--coordinator", f"localhost:{port}", "--num-processes", "2", "--process-id", str(i),
         "--join-timeout-s", "120"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        for i in (0, 1)]
    for proc in procs:
        log = proc.communicate(timeout=300)[0].decode()
        assert proc.returncode == 0, log
    runs["2 processes"] = json.loads((out / "ensemble.json").read_text())
    assert runs["2 processes"]["processes"] == 2 and runs["2 processes"]["devices"] == 4
    assert runs["2"]["devices"] == 1
    for k, v in runs["2 processes"]["outputs"].items():
        for q in ("mean", "q05", "q50", "q95"):
            assert v[q] == pytest.approx(runs["2"]["outputs"][k][q], rel=1e-9, abs=1e-9), (k, q)
    assert (out / "hazard.csv").read_text() == (tmp_path / "e2" / "hazard.csv").read_text()
    one, two = runs["1"], runs["2"]
    assert [m["basal.friction_deg"] for m in one["members"]] == [
        m["basal.friction_deg"] for m in two["members"]]
    assert len({m["basal.friction_deg"] for m in one["members"]}) == 4
    for k, v in one["outputs"].items():
        for q in ("mean", "q05", "q50", "q95"):
            assert v[q] == pytest.approx(two["outputs"][k][q], rel=1e-9, abs=1e-9), (k, q)
    assert {"runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
            "max_erosion_depth_m", "front_velocity_mps@x=80"} <= set(one["outputs"])
    assert one["members_per_s"] > 0 and one["unfinished_members"] == 0
    p = np.asarray(one["runout_exceedance"]["p_exceed"])
    assert np.all(np.diff(p) <= 0)
    rows = list(csv.DictReader((tmp_path / "e1" / "hazard.csv").read_text().splitlines()))
    for name in ("height_m", "velocity_mps", "erosion_m"):
        cols = sorted((c for c in rows[0] if c.startswith(f"p_{name}_gt_")),
                      key=lambda c: float(c.split("_gt_")[1]))
        assert len(cols) == 3
        for r in rows:
            ps = [float(r[c]) for c in cols]
            assert all(b <= a for a, b in itertools.pairwise(ps)) and 0 <= ps[-1] <= ps[0] <= 1
    for png in ("exceedance", "hazard"):
        assert (tmp_path / "e1" / f"{png}.png").exists()

    post = tmp_path / "posterior.json"
    post.write_text(json.dumps({"samples": {"entrainment.alpha0_mean_deg": [23.0, 23.0],
                                            "basal.friction_deg": [20.0, 20.0],
                                            "basal.turbulence_ms2": [500.0, 500.0]}}))
    assert main(["ensemble", str(TWIN), "--out", str(tmp_path / "same"), "--n", "2",
                 "--from-posterior", str(post)]) == 0
    same = json.loads((tmp_path / "same" / "ensemble.json").read_text())
    # members whose runs ran out of their step budget run again with it doubled; those
    # still unfinished then are counted and warned of. (The twin takes 378 steps here: one
    # doubling of 200 finishes it, and each doubling compiles the members' program anew.)
    cut = ["ensemble", str(TWIN), "--n", "2", "--from-posterior", str(post), "--set",
           "numerics.max_steps=200", "--set", "numerics.n_saves=2"]
    capsys.readouterr()
    assert main(cut + ["--out", str(tmp_path / "cut")]) == 0
    assert "2 of 2 members ran out of the step budget of 200" in capsys.readouterr().err
    done = json.loads((tmp_path / "cut" / "ensemble.json").read_text())
    assert done["unfinished_members"] == 0
    import jaxflow as jf

    two = sc.load(TWIN).with_overrides(["numerics.n_saves=2"])  # a budget it fits in
    finished = jf.simulate(two.path(), two.initial_state(), two.params(), two.config())
    for a in done["members"]:
        assert a["runout_distance_m"] == pytest.approx(float(finished.runout_distance_m),
                                                       rel=1e-9)
    from calibrate import ensemble

    monkeypatch.setattr(ensemble, "BUDGET_DOUBLINGS", 0)
    assert main(cut + ["--out", str(tmp_path / "cut0")]) == 0
    assert "2 of 2 members ran out of steps" in capsys.readouterr().err
    assert json.loads((tmp_path / "cut0" / "ensemble.json").read_text())[
        "unfinished_members"] == 2
    from jaxflow import outputs
    from jaxflow.cli import _executable_store, _run_scene

    scene = sc.load(TWIN)
    run = outputs.summary(scene, _run_scene(scene, "run", _executable_store(True))[0])
    for member in same["members"]:
        for k in ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
                  "max_erosion_depth_m"):
            assert member[k] == pytest.approx(run[k], rel=1e-9), k


def test_ensemble_refusals(tmp_path, capsys):
    out = tmp_path / "e"
    for argv, message in ((["--vary", "basal.friction_deg=uniform"], "give the bounds"),
                          (["--vary", "basal.friction_deg=triangular(3,1,2)"], "low <= mode"),
                          (["--vary", "basal.nope=normal(1,1)"], "not a continuous"),
                          (["--vary", "basal.friction_deg=normal(20,30)"],
                           "outside the key's physical range"),
                          (["--thresholds", "depth=1"], "NAME one of"),
                          (["--n", "0"], "--n and --batch must be >= 1"),
                          (["--coordinator", "localhost:1"], "go together"),
                          (["--coordinator", "localhost", "--num-processes", "2",
                            "--process-id", "0"], "expected HOST:PORT"),
                          (["--coordinator", "localhost:1", "--num-processes", "2",
                            "--process-id", "2"], "must be in 0..1")):
        assert main(["ensemble", str(TWIN), "--out", str(out)] + argv) == 2
        assert message in capsys.readouterr().err
    assert not out.exists()


def test_profile_knot_sensitivities_match_central_differences():
    """d(runout, final volume) / d(knot elevation) through the twin's run against central
    differences of the same run (1 mm steps: the volume jumps by ~0.02 % under ~0.05 m
    changes of a knot, a slice held or not); the bed's basis is the profile's own
    interpolation; raising every knot together changes nothing."""
    from calibrate.profile import knot_basis, knot_sensitivities, raised_run

    scene = sc.load(TWIN)
    basis = knot_basis(scene)
    z = np.asarray(scene.data["profile"]["z_m"], dtype=float)
    for k in range(len(z)):
        up = scene.with_overrides([f"profile.z_m={(z + np.eye(len(z))[k]).tolist()}"])
        np.testing.assert_allclose(np.asarray(up.path().z0 - scene.path().z0), basis[:, k],
                                   atol=1e-9)
    ks = knot_sensitivities(scene)
    run = jax.jit(raised_run(scene))
    h = 1e-3
    central = np.stack([(np.asarray(run(h * e)) - np.asarray(run(-h * e))) / (2 * h)
                        for e in np.eye(len(z))], axis=1)
    scale = np.max(np.abs(ks.per_m), axis=1, keepdims=True)
    assert np.all(np.abs(ks.per_m - central) <= 2e-3 * scale), (ks.per_m, central)
    assert np.all(np.abs(ks.per_m.sum(axis=1)) < 1e-6 * scale[:, 0])  # translation
    assert ks.values[0] == pytest.approx(float(run(np.zeros(len(z)))[0]), rel=1e-12)
    assert np.all(np.isfinite(ks.relief_elasticity))


def test_process_shares_gather_to_every_member_in_order():
    """Every process runs as many rows (`process_share`); their blocks, stacked in process
    order and cut to n as `run_members` gathers them, are the members 0..n-1."""
    from calibrate.ensemble import process_share

    for n in (1, 2, 5, 7, 8):
        for processes in (1, 2, 3, 4):
            shares = [process_share(n, processes, i) for i in range(processes)]
            assert len({len(s) for s in shares}) == 1
            np.testing.assert_array_equal(np.concatenate(shares)[:n], np.arange(n))


def test_local_view_beside_a_posterior(twin_problem):
    """`local_view` at the twin's truth: finite Gauss-Newton errors and correlation (an
    identifiable fit) and the one-at-a-time table, each step's sign as the step's."""
    from calibrate.posterior import local_view

    view = local_view(twin_problem, TRUTH, steps=(-0.1, 0.1))
    assert view["free"] == list(twin_problem.free) and view["laplace"]["identifiable"]
    assert all(np.isfinite(view["laplace"]["standard_errors"]))
    corr = np.asarray(view["laplace"]["correlation"])
    np.testing.assert_allclose(np.diag(corr), 1.0, rtol=1e-12)
    oat = np.asarray(view["one_at_a_time"]["percent_change"])
    assert oat.shape == (3, 2, len(view["one_at_a_time"]["outputs"])) and np.all(np.isfinite(oat))
    runout = view["one_at_a_time"]["outputs"].index("runout_distance_m")
    assert oat[1, 0, runout] > 0 > oat[1, 1, runout]  # less basal friction, longer runout


def test_the_report_says_how_a_fit_stopped():
    """A fit stopped by its iteration limit says by how much its misfit still moved, beside
    the 0.5 that one standard error adds to it, and which option gives it more iterations;
    one stopped where its tangent blew up says that instead."""
    from types import SimpleNamespace

    from calibrate.report import _stopping

    fit = lambda converged, history, slope=1.0: SimpleNamespace(
        converged=converged, history=history, p=np.ones(2), jacobian=np.full((3, 2), slope))
    assert _stopping(fit(True, [3.0, 1.0])) == "converged"
    text = _stopping(fit(False, [4.16867755, 4.16867754]))
    assert text.startswith("not converged") and "1.0e-08" in text and "--max-iter" in text
    assert _stopping(fit(False, [2.0])) == "not converged"
    # a start whose tangent blew up stops because its steps vanish: no advice to iterate on
    blown = _stopping(fit(False, [2.0, 2.0], slope=1e12))
    assert "tangent blew up" in blown and "--max-iter" not in blown


def test_a_parameter_at_its_bound_is_reported_and_not_identifiable(twin_problem):
    """A fit pushed against a bound (the fit's transform maps it to infinity) gives the
    bound's value and standard error, not the observations' answer: a note names it and
    the result is not identifiable (measured on Fjaerland, whose alpha0 mean ended 8e-5
    deg below its upper bound of 17.4 deg, 2026-12-25)."""
    from calibrate.fit import _at_bounds

    lo, hi = twin_problem.bounds["basal.friction_deg"]
    keys = twin_problem.free
    p = np.array([TRUTH[0], hi - 1e-5 * (hi - lo), TRUTH[2]])
    (note,) = _at_bounds(twin_problem, p)
    assert note.startswith("basal.friction_deg ended at its upper bound")
    assert _at_bounds(twin_problem, TRUTH) == []
    # in the log coordinate of a log-scale key: 1.0001 x its lower bound is at it
    xi_lo = twin_problem.bounds["basal.turbulence_ms2"][0]
    (low,) = _at_bounds(twin_problem, np.array([TRUTH[0], TRUTH[1], 1.0001 * xi_lo]))
    assert "basal.turbulence_ms2 ended at its lower bound" in low
    # a Jacobian that pins every parameter: the bound is then the only reason
    jac = 10 * np.eye(len(twin_problem.obs), len(keys)) / TRUTH[None, :]
    at = lambda q: cal.laplace(twin_problem, q, jac, linearity_check=False)
    assert at(TRUTH).identifiable
    unc = at(p)
    assert not unc.identifiable and any("upper bound" in n for n in unc.notes)


def test_fit_check_says_where_the_optimum_misses_the_observations():
    """The goodness of fit at the optimum: sum r^2 against chi-square with n - k degrees of
    freedom (the tail probability checked against SciPy's), and residuals beyond 3 sd named,
    with or without degrees of freedom. The residuals are the main job's (Tsing Shan, 4
    observations, 3 parameters) and Fjaerland's at their optima (2026-12-25)."""
    from types import SimpleNamespace

    from scipy.stats import chi2

    from calibrate.fit import fit_check

    four = SimpleNamespace(obs=[SimpleNamespace(label=k) for k in ("a", "b", "c", "d")],
                           free=("p", "q", "r"))
    tsing_shan = fit_check(four, [-2.61, -0.15, -0.20, 1.21])
    assert tsing_shan.dof == 1 and tsing_shan.misses == {}
    assert tsing_shan.p_value == pytest.approx(chi2.sf(tsing_shan.sum_sq, 1), rel=1e-10)
    assert tsing_shan.p_value < 0.01 and "p = 0.0039" in tsing_shan.note
    fjaerland = fit_check(four, [-0.29, -18.09, -3.99, -3.42])
    assert set(fjaerland.misses) == {"b", "c", "d"} and "b by -18.1 sd" in fjaerland.note
    assert fit_check(four, [0.5, 0.1, -0.3, 0.2]).note is None
    three = SimpleNamespace(obs=four.obs[:3], free=four.free)  # no degree of freedom
    exact = fit_check(three, [0.0, 4.5, 0.0])
    assert exact.p_value is None and exact.note == "Missed by more than 3 sd: b by +4.5 sd."
