"""Does a fit hold at finer slices, and is its run reproducible? The calibrated parameters
run again with `factor` times the scene's slices, and each observation's residual compared;
and each run again with every free parameter changed by a relative `PERTURBATION`.

A back-analysis fits the model *as discretised*: at the default 30 slices several cases'
outputs are far from their converged values (docs/benchmarks.md, "Every case from 30 to
960 slices"), and what the fit then matches may be partly the discretisation's error. The
residuals at the finer count show how far: their change is the shift of each simulated
value in units of its observation's standard deviation (the final volume's in log, as the
residuals are). Where one moves by more than `TOLERANCE_SD`, the calibrated values belong
to the scene's slice count, and the report says so.

A run can also amplify perturbations as small as rounding: Tsing Shan at 120 slices moves
its runout by 25 % under a relative change of 1e-12 in the basal friction
(docs/hard_cases.md). Its values are then one draw of a chaotic process, and neither they
nor their gradients mean anything. A smooth run's residuals move by about the sum of their
elasticities times `PERTURBATION` (~1e-8 sd on the cases); where either run's move by more
than `CHAOS_TOLERANCE_SD`, the report says that it amplifies perturbations.

And a run can end before its end time, where the step budget (a static size of the
compiled programs) runs out: a fit of it matches an unfinished run. `with_budget_for`
gives a fit a budget its start's run fits in, and the check says where the run at the
optimum ran out all the same (`ran_out_of_steps_at_n`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax
import numpy as np

from jaxflow._cores import map_on_cores
from jaxflow.scene import SceneError

from .problem import BUDGET_DOUBLINGS, Problem

TOLERANCE_SD = 0.5  # a shift of half an observation's sd is reported
PERTURBATION = 1e-9  # relative change of every free parameter for the reproducibility test
CHAOS_TOLERANCE_SD = 1e-3  # a residual moved by more than this under it: not reproducible


@dataclass
class ResolutionCheck:
    n_slices: int
    finer_n_slices: int
    residuals: np.ndarray  # at the scene's slices, per observation (the fit's)
    residuals_finer: np.ndarray  # at `finer_n_slices`
    simulated: list[float]
    simulated_finer: list[float]
    ran_out_of_steps: bool = False  # the finer run's
    # the largest residual change (sds) under the relative PERTURBATION, at each count
    perturbed_sd: float = 0.0
    perturbed_sd_finer: float = 0.0
    ran_out_of_steps_at_n: bool = False  # the run at the scene's slices, the fit's own
    notes: list[str] = field(default_factory=list)

    @property
    def shifts_sd(self) -> np.ndarray:
        """Each simulated value's change at the finer slices, in its observation's sds."""
        return self.residuals_finer - self.residuals

    @property
    def misfit(self) -> float:
        return 0.5 * float(self.residuals @ self.residuals)

    @property
    def misfit_finer(self) -> float:
        return 0.5 * float(self.residuals_finer @ self.residuals_finer)

    @property
    def reproducible(self) -> bool:
        """Neither run moves by more than `CHAOS_TOLERANCE_SD` under the perturbation."""
        return max(self.perturbed_sd, self.perturbed_sd_finer) <= CHAOS_TOLERANCE_SD

    @property
    def holds(self) -> bool:
        """Every shift within `TOLERANCE_SD`, both runs reproducible, both finished."""
        return (bool(np.all(np.abs(self.shifts_sd) <= TOLERANCE_SD)) and self.reproducible
                and not self.ran_out_of_steps and not self.ran_out_of_steps_at_n)

    def as_dict(self, problem: Problem) -> dict:
        by_label = lambda values: dict(zip((o.label for o in problem.obs), map(float, values),
                                           strict=True))
        return {"n_slices": self.n_slices, "finer_n_slices": self.finer_n_slices,
                "simulated": by_label(self.simulated),
                "simulated_finer": by_label(self.simulated_finer),
                "shifts_sd": by_label(self.shifts_sd),
                "misfit": self.misfit, "misfit_finer": self.misfit_finer,
                "tolerance_sd": TOLERANCE_SD, "perturbation": PERTURBATION,
                "perturbed_sd": self.perturbed_sd,
                "perturbed_sd_finer": self.perturbed_sd_finer,
                "chaos_tolerance_sd": CHAOS_TOLERANCE_SD, "reproducible": self.reproducible,
                "holds": self.holds, "finer_ran_out_of_steps": self.ran_out_of_steps,
                "ran_out_of_steps": self.ran_out_of_steps_at_n,
                "notes": self.notes}


def finer_problem(problem: Problem, factor: int) -> Problem:
    """The same problem (free keys, bounds, observations) on `factor` times the scene's
    slices, with `factor` times its step budget (the CFL step shrinks with the slices). A
    graded source's end share (`source.end_fraction`) shrinks by factor^2, the 1/N^2 rule
    under which the ends converge with the body (docs/model.md §2b; kept as it is, the
    finer run would refine the body only), and its budget grows by factor^2: its steps
    grow ~2.6-3x per doubling on Tsing Shan (docs/benchmarks.md)."""
    n = int(problem.scene.data["source"]["n_slices"])
    end = float(problem.scene.data["source"]["end_fraction"])
    budget = (factor**2 if end > 0 else factor) * problem.config.step_budget
    try:
        scene = problem.scene.with_overrides([f"source.n_slices={factor * n}",
                                              f"source.end_fraction={end / factor**2!r}",
                                              f"numerics.max_steps={budget}"])
        scene.initial_state()  # a grading impossible at the finer count raises here
    except (SceneError, ValueError) as err:
        raise SceneError(f"the resolution check at {factor * n} slices: {err}") from None
    return Problem(scene, problem.free, problem.bounds, store=problem.store)


def _residuals_and_flag(problem: Problem):
    def run(z, observed):
        result = problem.run(problem.to_p(z))
        return (problem.residuals_of(result, observed), result.ran_out_of_steps,
                result.steps_taken)
    return jax.jit(run)


def _flagged_runs(problem: Problem):
    """`run(z) -> (residuals, ran out of steps, steps taken)` through the problem's store:
    one program per problem, kept on it (as `ensemble._program` keeps the members'), so
    that it compiles once where there is no store."""
    cache = problem.__dict__
    if "_flagged_program" not in cache:
        cache["_flagged_program"] = _residuals_and_flag(problem)
    program = cache["_flagged_program"]
    call = problem._stored("residuals and step-budget flag")
    return lambda z: call(program, z, problem.observed)


def ran_out_of_steps(problem: Problem, p) -> bool:
    """Whether the run at p (user units) ran out of its step budget before its end: a fit
    there matched an unfinished run's values (raise `numerics.max_steps`)."""
    return bool(_flagged_runs(problem)(problem.to_z(np.asarray(p, dtype=float)))[1])


BUDGET_MARGIN = 2  # `with_budget_for`: the budget holds this many times the start's steps


def with_budget_for(problem: Problem, p) -> tuple[Problem, str | None]:
    """The problem with a step budget that holds `BUDGET_MARGIN` times the steps its run at
    p (user units; a fit's start) takes, doubled while that run runs out (at most
    `BUDGET_DOUBLINGS` times), and a note saying so; the problem itself, and None, where its
    budget already does. The budget is a static size of every compiled program: the
    automatic one (`RunoutConfig.step_budget`) is sized for ~30 equal slices, and a graded
    or finer source can need several times it (Tsing Shan at 60 slices with end slices of
    1/N^2: 42,100 steps against 20,800). Optimised parameters can need more steps than the
    start's; the resolution check says where the fit's own run ran out."""
    z = problem.to_z(np.asarray(p, dtype=float))
    budget = start = problem.config.step_budget
    _, short, steps = _flagged_runs(problem)(z)
    for _ in range(BUDGET_DOUBLINGS):
        if not bool(short):
            break
        budget *= 2
        problem = problem.with_step_budget(budget)
        _, short, steps = _flagged_runs(problem)(z)
    if BUDGET_MARGIN * int(steps) > budget:
        budget = BUDGET_MARGIN * int(steps)
        problem = problem.with_step_budget(budget)
    if budget == start:
        return problem, None
    if bool(short):
        return problem, (f"the run at the start still ran out of steps with a budget of "
                         f"{budget} (numerics.max_steps): its outputs are an unfinished "
                         "run's; raise it further")
    return problem, (f"the step budget is raised from {start} to {budget} "
                     f"(numerics.max_steps): the run at the start takes {int(steps)} steps")


REFITS = 2  # `refit_until_finished`: at most this many continued fits


def refit_until_finished(problem: Problem, result, refit) -> tuple[Problem, object, list[str]]:
    """Where the run at a fit's optimum (`result.p`) runs out of its step budget, the budget
    raised for that run (`with_budget_for` at the optimum) and the fit continued from there
    (`refit(problem, p)`, a new fit's result), while the new optimum's run still runs out,
    at most `REFITS` times. The start's budget can fall short of the optimum's: Tsing Shan's
    graded optimum creeps for longer on smaller end slices than its start. Returns (the
    problem, the fit, a note per continued fit)."""
    notes = []
    for _ in range(REFITS):
        if not ran_out_of_steps(problem, result.p):
            break
        before = problem.config.step_budget
        problem, _ = with_budget_for(problem, result.p)
        first, result = result, refit(problem, result.p)
        result = dataclasses.replace(result, iterations=first.iterations + result.iterations,
                                     time_s=first.time_s + result.time_s,
                                     history=list(first.history) + list(result.history))
        notes.append(f"the run at the fit's optimum ran out of its {before} steps: the step "
                     f"budget was raised to {problem.config.step_budget} (numerics.max_steps) "
                     "and the fit continued from that optimum")
    return problem, result, notes


def budget_note(n_slices: int) -> str:
    return (f"The calibrated parameters' run at {n_slices} slices ran out of steps before "
            "its end: the fit matched an unfinished run's values. Raise numerics.max_steps "
            "(--set numerics.max_steps=N) and calibrate again.")


def resolution_check(problem: Problem, p, residuals, factor: int = 2) -> ResolutionCheck:
    """The residuals at p (user units) on `factor` times the scene's slices, against
    `residuals`, those at the scene's (the fit's); and each count's response to a relative
    change of `PERTURBATION` in every free parameter (four runs in all)."""
    if factor < 2:
        raise ValueError(f"the resolution check's factor must be >= 2, got {factor}")
    fine = finer_problem(problem, factor)
    p = np.asarray(p, dtype=float)
    z, z_moved = problem.to_z(p), problem.to_z(p * (1 + PERTURBATION))
    run_fine, run = _flagged_runs(fine), _flagged_runs(problem)

    def both(at):  # the two programs side by side (a first call compiles its program once)
        return list(map_on_cores(lambda program: program(at), (run_fine, run)))

    (r_fine, short, _), (r, short_n, _) = both(z)
    (r_fine_moved, _, _), (r_moved, _, _) = both(z_moved)
    check = ResolutionCheck(
        int(problem.scene.data["source"]["n_slices"]),
        int(fine.scene.data["source"]["n_slices"]), np.asarray(residuals, dtype=float),
        np.asarray(r_fine, dtype=float), problem.simulated_from_residuals(residuals),
        fine.simulated_from_residuals(r_fine), bool(short), _largest_change(r, r_moved),
        _largest_change(r_fine, r_fine_moved), bool(short_n))
    check.notes = _notes(problem, check)
    return check


def _largest_change(a, b) -> float:
    d = np.abs(np.asarray(b, dtype=float) - np.asarray(a, dtype=float))
    return float(np.max(np.nan_to_num(d, nan=np.inf), initial=0.0))


def _notes(problem: Problem, check: ResolutionCheck) -> list[str]:
    notes = []
    for n, moved in ((check.n_slices, check.perturbed_sd),
                     (check.finer_n_slices, check.perturbed_sd_finer)):
        if moved > CHAOS_TOLERANCE_SD:
            notes.append(
                f"At {n} slices a relative change of {PERTURBATION:g} in every free "
                f"parameter moves a simulated value by {moved:.3g} sd: the run amplifies "
                "perturbations as small as rounding, so its values are not reproducible "
                "and its gradients mean nothing." + (
                    " On many slices the linearly implicit step's overshoot does this; "
                    "Newton steps of the implicit step (--set numerics.implicit_newton=4) "
                    "remove it (docs/hard_cases.md)." if not problem.config.implicit_newton
                    else " Newton steps of the implicit step are on; on Tsing Shan such "
                    "runs were found with a weak Voellmy drag (xi ~5000 m/s^2) on 60 and 120 "
                    "graded slices (docs/benchmarks.md)."))
    if check.ran_out_of_steps_at_n:
        notes.append(budget_note(check.n_slices))
    if check.ran_out_of_steps:
        notes.append(f"The run at {check.finer_n_slices} slices ran out of steps before its "
                     "end (raise numerics.max_steps): its values are an unfinished run's.")
    moved = [(o, a, b, d) for o, a, b, d in zip(problem.obs, check.simulated,
                                                 check.simulated_finer, check.shifts_sd,
                                                 strict=True) if abs(d) > TOLERANCE_SD]
    if moved:
        what = "; ".join(f"{o.label} {a:.4g} → {b:.4g} ({d:+.2f} sd)" for o, a, b, d in moved)
        notes.append(
            f"At {check.finer_n_slices} slices instead of {check.n_slices} the calibrated "
            f"parameters give {what}; the misfit is {check.misfit_finer:.4g} against "
            f"{check.misfit:.4g}. The fit is not converged in the number of slices: the "
            f"calibrated values belong to {check.n_slices} slices, and a forecast with them "
            "should be run at the same count (or calibrate again at more slices, "
            "--set source.n_slices=N)." + _grading_advice(problem, check.n_slices))
    return notes


def _grading_advice(problem: Problem, n: int) -> str:
    """For a source of equal slices: the configuration that converges in N on the shipped
    cases (docs/benchmarks.md, "Graded end slices with Newton steps")."""
    if float(problem.scene.data["source"]["end_fraction"]) > 0:
        return ""
    return (" With equal slices the mass's ends are resolved worst, and the eroded volume "
            "most of all: end slices of 1/N^2 of the source and Newton steps of the "
            f"implicit step (--set source.end_fraction={1 / n**2:.6g} --set "
            "numerics.implicit_newton=4) brought the shipped cases' runs within 4.4 % of "
            "their 120-slice runs at 30 slices and ~1 % at 60, at 1.6-8.6x the steps; "
            "grading the rear alone (--set source.end_fraction="
            f"{1 / n**2:.6g} --set source.graded_ends='rear') took the volumes within "
            "4.5 % at 30 slices in 1.7x the steps in all, the runouts within 2 %. A "
            "fit in either configuration has its own check (docs/benchmarks.md, \"Graded "
            "end slices with Newton steps\", \"The rear alone\").")
