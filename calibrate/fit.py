"""Optimisation (optax), multi-start, and the Gauss-Newton (Laplace) uncertainty.

Three optimisers share one loop (`fit`), each a small strategy object that proposes every
start's next point: optax's L-BFGS direction with an Armijo line search (`_LBFGS`), optax's
Adam (`_Adam`), and Levenberg-Marquardt (`_LevenbergMarquardt`; the misfit is a sum of
squares: each iteration takes the forward-mode residual Jacobian and solves the damped
Gauss-Newton system (J^T J + lambda diag(J^T J)) dz = -J^T r, Marquardt 1963; lambda
shrinks on success and grows on failure). For L-BFGS and Adam, gradients of the misfit by
forward mode (`jax.jacfwd` of the residuals, J^T r) or reverse mode (`jax.grad`).
`gradient_mode="auto"` (the default) picks by the number of free parameters from what
`jaxflow bench` measures on Tsing Shan (docs/benchmarks.md): forward mode for one
parameter, reverse mode from two on (forward mode's cost grows with every tangent; reverse
mode's is one backward sweep). The Jacobian for the Gauss-Newton covariance at the optimum
is computed once, in forward mode.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxflow._cores import map_on_cores

from .problem import OUTPUTS, Problem


def latin_hypercube(n: int, dim: int, seed: int = 0) -> np.ndarray:
    """A Latin-hypercube design of n points in (0, 1)^dim (one point per stratum per axis)."""
    rng = np.random.default_rng(seed)
    u = (rng.permuted(np.tile(np.arange(n), (dim, 1)), axis=1).T + rng.uniform(size=(n, dim)))
    return u / n


@dataclass
class FitResult:
    p: np.ndarray  # best parameters (user units)
    misfit: float
    residuals: np.ndarray
    history: list  # misfit per iteration of the best start
    all_misfits: list  # final misfit of every start
    starts_p: np.ndarray  # starting points (user units)
    ends_p: np.ndarray  # where every start ended (user units)
    iterations: int
    converged: bool
    time_s: float
    gradient_mode: str
    optimizer: str
    jacobian: np.ndarray = field(default=None)  # d r / d p at the optimum


def _start_points(problem: Problem, starts: int, start_p, spread: float, seed: int):
    if start_p is not None:
        base = np.asarray(start_p, dtype=float)
        return base[None, :] if starts <= 1 else np.vstack(
            [base] + [base * (1 + spread * (2 * u - 1)) for u in
                      latin_hypercube(starts - 1, len(base), seed)])
    lo = np.array([problem.bounds[k][0] for k in problem.free])
    hi = np.array([problem.bounds[k][1] for k in problem.free])
    u = latin_hypercube(starts, len(lo), seed)
    # stay inside the bounds' interior, where the transform is not flat
    return lo + (hi - lo) * (0.1 + 0.8 * u)


OPTIMIZERS = ("lbfgs", "adam", "lm")


def _lm_step(jac: np.ndarray, r: np.ndarray, lam: np.ndarray, max_dz: float) -> np.ndarray:
    """Levenberg-Marquardt steps for every start: (J^T J + lam D) dz = -J^T r with D the
    diagonal of J^T J (floored so a flat direction still gets damping), capped at max_dz."""
    out = np.zeros(jac.shape[::2])
    for i in range(len(r)):
        with np.errstate(over="ignore", invalid="ignore"):  # a blown-up tangent: no step
            a = jac[i].T @ jac[i]
        d = np.maximum(np.diag(a), 1e-12 * max(float(np.max(np.diag(a))), 1e-300))
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                dz = np.linalg.solve(a + lam[i] * np.diag(d), -jac[i].T @ r[i])
        except (np.linalg.LinAlgError, ValueError):
            dz = np.zeros(jac.shape[2])
        size = float(np.max(np.abs(dz))) if dz.size else 0.0
        out[i] = dz * min(1.0, max_dz / max(size, 1e-300)) if np.all(np.isfinite(dz)) else 0.0
    return out


LM_ACCEPT = 1e-3  # the smallest gain ratio a Levenberg-Marquardt step is accepted with


def _gain_ratio(jac, r, dz, value, trial_value):
    """rho = actual / predicted misfit decrease of each start's step dz, the prediction
    from the Gauss-Newton model 1/2 |r + J dz|^2 (Madsen, Nielsen & Tingleff 2004, "Methods
    for non-linear least squares problems", eq. 2.18); -inf where the trial is not finite
    or nothing was predicted."""
    out = np.full(len(r), -np.inf)
    for i in range(len(r)):
        with np.errstate(over="ignore", invalid="ignore"):
            lin = r[i] + jac[i] @ dz[i]
            predicted = value[i] - 0.5 * float(lin @ lin)
        if np.isfinite(trial_value[i]) and np.isfinite(predicted) and predicted > 0:
            out[i] = (value[i] - trial_value[i]) / predicted
    return out


def _lm_damping(lam, nu, gain, ok, settled):
    """Nielsen's update of the damping (Madsen, Nielsen & Tingleff 2004, Algorithm 3.16):
    after an accepted step lam *= max(1/3, 1 - (2 rho - 1)^3) and nu = 2 (a good linear
    model relaxes the damping, a poor one keeps it); after a rejected one lam *= nu and nu
    doubles. Starts already settled keep theirs."""
    shrink = np.maximum(1 / 3, 1 - (2 * np.where(ok, gain, 0.0) - 1) ** 3)
    new_lam = np.where(ok, np.maximum(lam * shrink, 1e-12), lam * nu)
    new_nu = np.where(ok, 2.0, nu * 2)
    return np.where(settled, lam, new_lam), np.where(settled, nu, new_nu)


def _per_start(mask, new, old):
    """The optimiser state of every start: `new` where `mask`, else `old` (leading axis)."""
    if not jax.tree.leaves(new):  # a stateless optimiser (Levenberg-Marquardt)
        return new
    mask = jnp.asarray(mask)
    return jax.tree.map(lambda a, b: jnp.where(
        jnp.reshape(mask, (-1,) + (1,) * (jnp.ndim(a) - 1)), a, b), new, old)


@dataclass
class _Iterate:
    """Every start's point and what was evaluated there (leading axis: starts)."""

    z: np.ndarray  # logit coordinates
    value: np.ndarray  # misfit
    grad: np.ndarray
    res: np.ndarray | None  # residuals and their Jacobian (forward mode only)
    jac: np.ndarray | None
    state: object  # the optimiser's state
    done: np.ndarray  # starts that have stopped


class _LevenbergMarquardt:
    """The damped Gauss-Newton step with Nielsen's damping (`_lm_step`, `_gain_ratio`,
    `_lm_damping`): the damping rises until each start's step is accepted (8 trials)."""

    counts_failures = True  # two iterations without an accepted step end a start

    def __init__(self, n_starts: int, misfits, max_dz: float):
        self.misfits, self.max_dz = misfits, max_dz
        self.lam = np.full(n_starts, 1e-2)  # the damping per start, and its growth
        self.nu = np.full(n_starts, 2.0)
        self.opt = optax.identity()  # no optax state of its own

    def propose(self, it: _Iterate):
        jac, res, value = np.asarray(it.jac), np.asarray(it.res), np.asarray(it.value)
        accepted = np.zeros(len(value), dtype=bool)
        dz = np.zeros(it.z.shape)
        for _ in range(8):  # all starts per trial
            trial_dz = _lm_step(jac, res, self.lam, self.max_dz)
            tv = self.misfits(it.z + trial_dz)
            gain = _gain_ratio(jac, res, trial_dz, value, tv)
            ok = (gain > LM_ACCEPT) & ~accepted & ~it.done
            dz = np.where(ok[:, None], trial_dz, dz)
            self.lam, self.nu = _lm_damping(self.lam, self.nu, gain, ok, accepted | it.done)
            accepted |= ok
            if (accepted | it.done).all():
                break
        move = accepted & ~it.done
        return np.where(move[:, None], it.z + dz, it.z), move, it.state

    def after_failure(self, failed, z, state):
        return state


class _LBFGS:
    """optax's L-BFGS direction (`optax.scale_by_lbfgs`), capped at max_dz in every logit
    coordinate, with an Armijo backtracking line search (12 halvings). A start whose
    direction does not descend (a curvature pair with y.s <= 0 can make one), or whose line
    search fails, has its memory reset and takes the capped steepest descent."""

    counts_failures = True

    def __init__(self, misfits, max_dz: float):
        self.misfits, self.max_dz = misfits, max_dz
        self.opt = optax.scale_by_lbfgs()
        self.update = jax.jit(jax.vmap(self.opt.update))

    def _capped(self, d):
        size = np.max(np.abs(d), axis=1)
        return d * np.minimum(1.0, self.max_dz / np.maximum(size, 1e-300))[:, None]

    def propose(self, it: _Iterate):
        direction, new_state = self.update(it.grad, it.state, it.z)
        direction = self._capped(-np.asarray(direction))  # scale_by_lbfgs returns H g
        slope = np.sum(it.grad * direction, axis=1)
        ascent = ~(slope < 0) & ~it.done
        if ascent.any():
            new_state = _per_start(ascent, jax.vmap(self.opt.init)(it.z), new_state)
            direction = np.where(ascent[:, None], self._capped(-it.grad), direction)
            slope = np.sum(it.grad * direction, axis=1)
        value = it.value
        step = np.ones(len(value))
        accepted = np.zeros(len(value), dtype=bool)
        for _ in range(12):  # all starts per trial
            tv = self.misfits(it.z + step[:, None] * direction)
            accepted |= np.isfinite(tv) & (tv <= value + 1e-4 * step * slope)
            if accepted.all():
                break
            step = np.where(accepted, step, step / 2)
        move = accepted & ~it.done
        z_new = np.where(move[:, None], it.z + step[:, None] * direction, it.z)
        return z_new, move, new_state

    def after_failure(self, failed, z, state):
        return _per_start(failed, jax.vmap(self.opt.init)(z), state) if failed.any() else state


class _Adam:
    """`optax.adam`: every start not done moves by its update."""

    counts_failures = False

    def __init__(self, learning_rate: float):
        self.opt = optax.adam(learning_rate)
        self.update = jax.jit(jax.vmap(self.opt.update))

    def propose(self, it: _Iterate):
        direction, new_state = self.update(it.grad, it.state, it.z)
        move = ~it.done
        z_new = np.where(move[:, None], it.z + np.asarray(direction), it.z)
        return z_new, move, new_state

    def after_failure(self, failed, z, state):
        return state


def _evaluator(problem: Problem, gradient_mode: str):
    """(misfit, gradient, residuals, Jacobian) at every start's point from the problem's
    compiled programs, called start by start (side by side, `_each`): under vmap the
    simulation's skipped steps (lax.cond) would all be computed (`jaxflow.simulate`).
    Residuals and Jacobian in forward mode only (None otherwise). NumPy arrays: the
    optimisers' arithmetic between the runs is on the host (each operation on a JAX array
    would be a compiled program)."""
    programs = problem.compiled

    def one(z):
        if gradient_mode == "forward":
            r, jac = map(np.asarray, programs["residuals_and_jacobian"](z))
            return 0.5 * np.sum(r**2), jac.T @ r, r, jac
        v, g = programs["value_and_grad"](z)
        return np.asarray(v), np.asarray(g), None, None

    return lambda zs: jax.tree.map(lambda *a: None if a[0] is None else np.stack(a),
                                   *_each(one, zs), is_leaf=lambda a: a is None)


def _each(fn, zs) -> list:
    """`fn` at every start's point: the first alone (its call may compile the program, once),
    the others side by side (`map_on_cores`)."""
    return [fn(zs[0]), *map_on_cores(fn, zs[1:])] if len(zs) else []


def _show_progress(it: int, max_iter: int, best: float) -> None:
    n = int(30 * it / max_iter)
    sys.stderr.write(f"\rcalibrate [{'#' * n}{'.' * (30 - n)}] it {it:3d}  best misfit "
                     f"{best:.4g}")
    sys.stderr.flush()


def fit(problem: Problem, *, optimizer: str = "lm", starts: int = 4, max_iter: int = 40,
        start_p=None, spread: float = 0.3, gtol: float = 1e-6, ftol: float = 1e-10,
        learning_rate: float = 0.1, gradient_mode: str = "auto", seed: int = 0,
        max_dz: float = 1.0, progress: bool | None = None) -> FitResult:
    """Minimise the misfit from `starts` points (a Latin hypercube in the bounds, or
    `start_p` and points within +-`spread` of it), all starts advanced together.

    `optimizer="lm"` (the default: it fitted every field case better and sooner than L-BFGS,
    docs/calibration.md): `_LevenbergMarquardt` on the residuals (forward-mode Jacobian
    every iteration, whatever `gradient_mode` says); `"lbfgs"`: `_LBFGS`; `"adam"`:
    `_Adam`. Two compiled programs serve every iteration, called for each start: the
    value-and-gradient and the misfit, for the searches' trials (a search inside the compiled
    update would trace the whole simulation once per branch). Stops when every start's
    gradient norm is below `gtol`, its misfit changes by less than `ftol` (relative), it
    failed twice in a row (L-BFGS, LM), or after `max_iter`."""
    t0 = time.perf_counter()
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    if gradient_mode not in ("auto", "forward", "reverse"):
        raise ValueError(f"gradient_mode must be 'auto', 'forward' or 'reverse', got "
                         f"{gradient_mode!r}")
    if optimizer == "lm":
        gradient_mode = "forward"
    elif gradient_mode == "auto":
        gradient_mode = "forward" if len(problem.free) == 1 else "reverse"
    evaluate = _evaluator(problem, gradient_mode)
    misfit1 = problem.compiled["misfit"]
    misfits = lambda zs: np.stack(_each(misfit1, zs))
    p0 = _start_points(problem, starts, start_p, spread, seed)
    strategy = {"lm": lambda: _LevenbergMarquardt(len(p0), misfits, max_dz),
                "lbfgs": lambda: _LBFGS(misfits, max_dz),
                "adam": lambda: _Adam(learning_rate)}[optimizer]()
    z = np.stack([problem.to_z(p) for p in p0])
    problem.compile_ahead(z[0])  # (with a store: the trials' program beside the first Jacobian)
    it = _Iterate(z, *evaluate(z), state=jax.vmap(strategy.opt.init)(z),
                  done=np.zeros(len(p0), dtype=bool))
    fails = np.zeros(len(p0), dtype=int)
    history = [np.asarray(it.value)]
    show = sys.stderr.isatty() if progress is None else progress
    n_it = 0
    for n_it in range(1, max_iter + 1):
        z_new, move, new_state = strategy.propose(it)
        state = _per_start(move, new_state, it.state)
        failed = ~move & ~it.done
        if strategy.counts_failures:
            fails = np.where(failed, fails + 1, 0)
            state = strategy.after_failure(failed, it.z, state)
        prev = np.asarray(it.value)
        it = _Iterate(z_new, *evaluate(z_new), state=state, done=it.done)
        v = np.asarray(it.value)
        history.append(v)
        gnorm = np.linalg.norm(it.grad, axis=1)
        rel = np.abs(prev - v) / np.maximum(np.abs(v), 1e-300)
        it.done = it.done | (gnorm < gtol) | ((rel < ftol) & move) | (v < 1e-20) | (fails >= 2)
        if show:
            _show_progress(n_it, max_iter, float(v.min()))
        if it.done.all():
            break
    if show:
        sys.stderr.write("\n")
    return _result(problem, it, p0, history, n_it, optimizer, gradient_mode,
                   time.perf_counter() - t0)


TANGENT_LIMIT = 1e8  # sds per unit relative change beyond which a tangent blew up


def _per_relative_change(jac: np.ndarray, p: np.ndarray):
    """(the parameters' scales |p| (1 where p = 0), the Jacobian d r / d ln p)."""
    unit = np.where(np.abs(p) > 0, np.abs(p), 1.0)
    return unit, np.asarray(jac) * unit[None, :]


def largest_relative_slope(jac: np.ndarray, p: np.ndarray) -> float:
    """max |d r / d ln p| of a residual Jacobian in user units (sds per unit relative
    change of a parameter), inf where an entry is not finite."""
    _, jac_rel = _per_relative_change(jac, np.asarray(p, dtype=float))
    return float(np.max(np.abs(np.nan_to_num(jac_rel, nan=np.inf)), initial=0.0))


def tangent_blew_up(jac: np.ndarray, p: np.ndarray) -> bool:
    """Whether a residual Jacobian in user units is beyond TANGENT_LIMIT: a fit's steps
    vanish there, so a start that stops at such a point stops without a minimum."""
    return largest_relative_slope(jac, p) > TANGENT_LIMIT


def _result(problem: Problem, it: _Iterate, p0, history, iterations: int, optimizer: str,
            gradient_mode: str, time_s: float) -> FitResult:
    """The best start's `FitResult`, with its residual Jacobian in user units."""
    final = np.asarray(it.value)
    best = int(np.nanargmin(final))
    ends_p, dp_dz = problem.p_and_dp_dz(it.z)
    p_best = ends_p[best]
    if it.jac is not None:  # forward mode: the last evaluation's
        r_best = it.res[best]
        jac = it.jac[best] / dp_dz[best][None, :]
    else:
        r_best, jac = problem.jacobian_p(p_best)
    usable = not tangent_blew_up(jac, p_best)  # its steps vanish, not at a minimum
    return FitResult(
        p=p_best, misfit=float(final[best]), residuals=r_best,
        history=[float(h[best]) for h in history], all_misfits=final.tolist(), starts_p=p0,
        ends_p=ends_p, iterations=iterations,
        converged=bool(it.done[best]) and usable, time_s=time_s, gradient_mode=gradient_mode,
        optimizer=optimizer, jacobian=jac)


@dataclass
class Uncertainty:
    covariance: np.ndarray
    standard_errors: np.ndarray
    correlation: np.ndarray
    eigenvalues: np.ndarray
    identifiable: bool
    notes: list


FIT_P_LIMIT = 0.01  # below this chi-square tail probability the fit misses beyond the sds
MISS_SDS = 3.0  # a residual beyond this many sds is named


@dataclass
class FitCheck:
    """How well the optimum reaches the observations (`fit_check`)."""

    sum_sq: float  # sum r^2, r in sds
    dof: int  # observations less free parameters
    p_value: float | None  # P(chi^2_dof >= sum_sq); None without a degree of freedom
    misses: dict  # observation label -> residual (sds), where |r| > MISS_SDS
    note: str | None  # the plain-words verdict where the fit misses, else None


def fit_check(problem: Problem, residuals) -> FitCheck:
    """Goodness of fit at the optimum. Where the model can reach the observations and their
    sds are their errors, the residual sum of squares of a least-squares fit is close to
    chi-square with n - k degrees of freedom (n observations, k free parameters; exact for
    a linear model, asymptotic for a nonlinear one). A tail probability below FIT_P_LIMIT
    says the fit misses the observations by more than their sds allow, and so that the
    standard errors, which assume it does not, are too small. Residuals beyond MISS_SDS are
    named, with or without degrees of freedom."""
    r = np.asarray(residuals, dtype=float)
    sum_sq, dof = float(r @ r), len(problem.obs) - len(problem.free)
    p_value = (float(jax.scipy.special.gammaincc(dof / 2, sum_sq / 2)) if dof > 0
               and np.isfinite(sum_sq) else None)
    misses = {o.label: float(v) for o, v in zip(problem.obs, r, strict=True)
              if not abs(v) <= MISS_SDS}
    parts = []
    if p_value is not None and p_value < FIT_P_LIMIT:
        parts.append(f"The calibrated model misses the observations by more than their sds "
                     f"allow: sum r^2 = {sum_sq:.3g} over {len(problem.obs)} observations and "
                     f"{len(problem.free)} free parameters (chi-square with {dof} degree"
                     f"{'s' if dof > 1 else ''} of freedom: p = {p_value:.2g}). Either the "
                     "sds are too small or the model on this scene cannot reproduce the "
                     "observations; the standard errors, which assume it can, are then too "
                     f"small (scaled by sqrt(sum r^2 / {dof}) = {math.sqrt(sum_sq / dof):.2g} "
                     "they would absorb the misfit).")
    if misses:
        listed = ", ".join(f"{k} by {v:+.1f} sd" for k, v in misses.items())
        parts.append(f"Missed by more than {MISS_SDS:g} sd: {listed}.")
    return FitCheck(sum_sq, dof, p_value, misses, " ".join(parts) or None)


@dataclass
class GaussNewton:
    """The Gauss-Newton covariance and what the notes read off it (`gauss_newton`)."""

    covariance: np.ndarray  # user units; inf where not all directions are determined
    standard_errors: np.ndarray
    correlation: np.ndarray
    eigenvalues: np.ndarray  # of J^T J per relative change
    eigenvectors: np.ndarray
    determined: np.ndarray  # per eigenvalue: above the rank threshold
    jac_rel: np.ndarray  # d r / d ln p (zero where the tangent blew up)
    largest: float  # the largest |d r / d ln p| (before zeroing)
    blown: bool  # that largest entry is above the tangent limit


def gauss_newton(jac: np.ndarray, p: np.ndarray,
                 tangent_limit: float = TANGENT_LIMIT) -> GaussNewton:
    """(J^T J)^-1 from the residual Jacobian in user units (residuals already divided by
    their sd). Rank and directions on the Jacobian per relative change (d r / d ln p), which
    does not depend on the parameters' units; the covariance back in user units. A residual
    that moves by more than `tangent_limit` sds per unit relative change of a parameter
    (one sd under a ~1e-8 relative change) is not a derivative of the physics but a tangent
    that blew up (measured on Yigong: 1e116-1e166, docs/hard_cases.md): no covariance then."""
    p = np.asarray(p, dtype=float)
    unit, jac_rel = _per_relative_change(jac, p)
    big = largest_relative_slope(jac, p)
    blown = big > tangent_limit
    if blown:
        jac_rel = np.zeros_like(jac_rel)
    with np.errstate(over="ignore", invalid="ignore"):
        w, v = np.linalg.eigh(jac_rel.T @ jac_rel)
    scale = max(float(w.max()), 1e-300)
    ok = (w > 1e-12 * scale) & (not blown)
    inv_w = np.where(ok, 1 / np.where(ok, w, 1), np.inf)
    n = len(p)
    cov = unit[:, None] * ((v * inv_w) @ v.T) * unit[None, :] if ok.all() else np.full(
        (n, n), np.inf)
    with np.errstate(invalid="ignore"):
        se = np.sqrt(np.diag(cov)) if ok.all() else np.full(n, np.inf)
        corr = cov / np.outer(se, se) if ok.all() else np.full_like(cov, np.nan)
    return GaussNewton(cov, se, corr, w, v, ok, jac_rel, big, blown)


def _local_notes(problem: Problem, p: np.ndarray, gn: GaussNewton, rel_se_limit: float,
                 corr_limit: float) -> tuple[list, bool]:
    """What the covariance itself says, in plain words, and whether it leaves some
    parameter undetermined or poorly determined."""
    names, notes = problem.free, []
    if gn.blown:
        notes.append(f"The residual Jacobian is not usable (entries up to {gn.largest:.1e} sds "
                     "per unit relative change): the simulation's tangent blew up at this "
                     "point, so neither the optimiser's steps nor these standard errors mean "
                     "anything here (docs/hard_cases.md)." + (
                         " On many slices the linearly implicit step's overshoot does this; "
                         "Newton steps of the implicit step (--set numerics.implicit_newton=4) "
                         "kept it bounded on Tsing Shan at 120 equal and 60 graded slices."
                         if not problem.config.implicit_newton else ""))
    # An observation that responds to no free parameter at the optimum carries no information
    # there (measured on Faucon: the erosion depth at the layer's full thickness; a station the
    # front never reaches).
    row = np.max(np.abs(gn.jac_rel), axis=1) if gn.jac_rel.size else np.zeros(0)
    dead = [] if gn.blown else [o.label for o, r in zip(problem.obs, row, strict=True)
                                if r < 1e-8 * max(float(row.max()), 1e-300)]
    if dead:
        notes.append(f"At the optimum {', '.join(dead)} respond(s) to none of the free "
                     "parameters (saturated: e.g. erosion down to the erodible layer's full "
                     "thickness, or a station the front does not reach), so they constrain "
                     "nothing there.")
    undetermined = not gn.blown and (not gn.determined.all()
                                     or len(problem.obs) - len(dead) < len(names))
    if undetermined:
        k = int(np.argmin(gn.eigenvalues))
        v = gn.eigenvectors
        combo = " + ".join(f"{v[i, k]:+.2f}·ln({names[i]})" for i in range(len(names))
                           if abs(v[i, k]) > 0.1)
        notes.append(f"The observations ({len(problem.obs) - len(dead)} informative) cannot "
                     f"pin all {len(names)} parameters: the combination {combo} is not "
                     "determined by them.")
    se, corr = gn.standard_errors, gn.correlation
    poor = np.isfinite(se) & (np.abs(se) > rel_se_limit * np.abs(p))
    for i in np.flatnonzero(poor):
        notes.append(f"{names[i]} is poorly determined: standard error {se[i]:.3g} is "
                     f"more than {rel_se_limit:.0%} of its value {p[i]:.3g}.")
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) > corr_limit:
                notes.append(f"{names[i]} and {names[j]} trade off (correlation "
                             f"{corr[i, j]:+.3f}): the observations constrain a combination "
                             f"of them better than either.")
    return notes, undetermined or bool(poor.any())


BOUND_MARGIN = 1e-3  # of a key's range (in its transform's coordinate): "at a bound"


def _at_bounds(problem: Problem, p: np.ndarray, margin: float = BOUND_MARGIN) -> list[str]:
    """A note for each parameter that ended within `margin` of its range from a bound, as
    the fit's transform places it (`Problem.range_fractions`: uniform in log for log-scale
    keys). The transform maps each bound to infinity, so such a parameter was pushed
    against the edge of what the model allows: the observations ask for more, and neither
    its value nor its standard error is the observations' answer."""
    notes = []
    for key, v, f in zip(problem.free, p, problem.range_fractions(p), strict=True):
        lo, hi = problem.bounds[key]
        if min(f, 1 - f) < margin:
            side, bound = ("upper", hi) if f > 0.5 else ("lower", lo)
            notes.append(f"{key} ended at its {side} bound ({float(v):.4g}, bound {bound:g}): "
                         "the observations pull it beyond its range, so its value and "
                         "standard error are the bound's, not an answer of the "
                         "observations; the scene or the observations are at odds with the "
                         "model there.")
    return notes


def _competing_minimum(names, fit: FitResult, p: np.ndarray, se: np.ndarray,
                       misfit_margin: float) -> str | None:
    """The note on another start that ended within `misfit_margin` of the best misfit but
    more than 3 standard errors away in some parameter, or None."""
    best = float(np.nanmin(fit.all_misfits))
    for q, m in zip(fit.ends_p, fit.all_misfits, strict=True):
        far = np.abs(np.asarray(q) - p) > 3 * se
        if np.isfinite(m) and m <= best + misfit_margin and far.any():
            where = ", ".join(f"{names[i]} {q[i]:.4g}" for i in range(len(names)))
            return (f"Another start ended at a competing minimum ({where}; misfit {m:.3g} "
                    f"against {best:.3g}), more than 3 standard errors away: the "
                    "observations do not decide between them and the standard errors above "
                    "understate the uncertainty.")
    return None


def _nonlinearity(problem: Problem, p: np.ndarray, jac: np.ndarray, se: np.ndarray,
                  limit: float) -> str | None:
    """The note on the misfit within one standard error straying from the Gauss-Newton
    quadratic by more than `limit` times either way (`_linearity`, 2 n + 1 runs), or None."""
    worst = _linearity(problem, p, jac, se)
    if worst is None or 1 / limit <= worst[3] <= limit:
        return None
    i, sign, (pred, got), _ = worst
    return (f"Within one standard error of {problem.free[i]} the misfit is far from the "
            f"Gauss-Newton quadratic (at {sign}se it predicts {pred:+.3g}, the model gives "
            f"{got:+.3g}): the standard errors are a local statement that does not hold at "
            "their own scale; profile the misfit before relying on them.")


def laplace(problem: Problem, p: np.ndarray, jacobian: np.ndarray | None = None,
            rel_se_limit: float = 0.5, corr_limit: float = 0.95, *,
            fit: FitResult | None = None, misfit_margin: float = 2.0,
            tangent_limit: float = TANGENT_LIMIT, linearity_check: bool = True,
            linearity_limit: float = 3.0) -> Uncertainty:
    """Gauss-Newton (Laplace) covariance (`gauss_newton`) at p, with plain-words notes.

    The covariance is local. Given the `fit`, every other start that ended within
    `misfit_margin` of the best misfit (in 1/2 sum r^2; 2 is a 2-sigma change for one
    parameter) but more than 3 standard errors away in some parameter is a competing
    minimum: the observations then do not decide between them, which the local errors
    cannot show, and the result is reported as not identifiable.

    With `linearity_check`, the model is run at p +- one standard error of each parameter
    (2 n + 1 runs) and the misfit's change compared with the Gauss-Newton quadratic's,
    r.J d + 1/2 |J d|^2: where they differ by more than `linearity_limit` times either way,
    the errors are a local statement that fails at their own scale (measured on a noisy
    Zymoetz twin, docs/calibration.md) and the result is reported as not identifiable."""
    if jacobian is None and fit is not None:
        jacobian = fit.jacobian
    jac = jacobian if jacobian is not None else problem.jacobian_p(p)[1]
    p = np.asarray(p, dtype=float)
    gn = gauss_newton(jac, p, tangent_limit)
    notes, vague = _local_notes(problem, p, gn, rel_se_limit, corr_limit)
    edges = _at_bounds(problem, p)
    notes += edges
    finite = bool(gn.determined.all()) and bool(np.all(np.isfinite(gn.standard_errors)))
    competing = _competing_minimum(problem.free, fit, p, gn.standard_errors,
                                   misfit_margin) if fit is not None and finite else None
    nonlinear = _nonlinearity(problem, p, np.asarray(jac), gn.standard_errors,
                              linearity_limit) if linearity_check and finite else None
    notes += [n for n in (competing, nonlinear) if n is not None]
    identifiable = (bool(gn.determined.all()) and not vague and competing is None
                    and nonlinear is None and not edges)
    if identifiable and not notes:
        notes.append("All free parameters are determined by the observations at this optimum "
                     "(Gauss-Newton approximation).")
    return Uncertainty(gn.covariance, gn.standard_errors, gn.correlation, gn.eigenvalues,
                       identifiable, notes)


def _linearity(problem: Problem, p: np.ndarray, jac: np.ndarray, se: np.ndarray):
    """The worst ratio of the misfit's change at p +- se_i e_i (inside the bounds) to the
    Gauss-Newton prediction: (i, sign, (predicted, found), ratio), or None."""
    residuals = lambda q: np.asarray(problem.compiled["residuals"](problem.to_z(q)))
    r0 = residuals(p)
    base = 0.5 * float(r0 @ r0)
    worst = None
    for i, key in enumerate(problem.free):
        lo, hi = problem.bounds[key]
        for sign in (+1, -1):
            q = p.copy()
            q[i] = np.clip(p[i] + sign * se[i], lo, hi)
            d = q - p
            if d[i] == 0:
                continue
            jd = jac @ d
            pred = float(r0 @ jd + 0.5 * jd @ jd)
            r = residuals(q)
            got = 0.5 * float(r @ r) - base
            # (pred < 0 away from an exact minimum: the ratio still compares like with like;
            # opposite signs mean the quadratic has the wrong direction)
            ratio = got / pred if pred != 0 else np.inf
            score = abs(math.log(ratio)) if ratio > 0 and np.isfinite(ratio) else np.inf
            if worst is None or score > worst[4]:
                worst = (i, "+" if sign > 0 else "-", (pred, got), ratio, score)
    return None if worst is None else worst[:4]


def elasticities(problem: Problem, p) -> np.ndarray:
    """d ln y / d ln p of every output in :data:`OUTPUTS` w.r.t. every free parameter."""
    p = np.asarray(p, dtype=float)
    y, jac = map(np.asarray, problem.compiled["outputs_and_jacobian"](jnp.asarray(p)))
    safe = np.where(np.abs(y) > 0, y, 1.0)
    return np.where(np.abs(y)[:, None] > 0, jac * p[None, :] / safe[:, None], 0.0)


SMOOTHNESS_STEPS = (0.001, 0.01)  # relative steps of the central-difference check
SMOOTHNESS_TOLERANCE = 0.1  # autodiff vs central difference, relative to the larger
SMOOTHNESS_FLOOR = 0.01  # elasticities both below this in size agree (no response)
MAIN_OUTPUTS = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps")
# Scene overrides that smooth the slices' forward map: the rear end extrapolated, the
# regularised hold and two Newton steps of the implicit step. Together they left 2 of the
# shipped cases' 126 main-output checks flagged (one a slope break) against 8 as shipped;
# one Newton step left 5, four the same 2 as two (docs/calibration.md, "The three options
# together"). They change the outputs.
SMOOTH_NEWTON_STEPS = 2
SMOOTH_SETTINGS = ('numerics.extrapolated_ends="rear"', "numerics.hold_speed_mps=0.001",
                   f"numerics.implicit_newton={SMOOTH_NEWTON_STEPS}")


def as_set_options(settings) -> list[str]:
    """Scene overrides (`KEY=VALUE`) as the CLI's `--set 'KEY=VALUE'` options."""
    return [f"--set '{o}'" for o in settings]


def smooth_settings_apply(config) -> bool:
    """Whether `SMOOTH_SETTINGS` would change a run of `config`: the slices (the blocks
    have no extrapolated ends) without all three already set (Newton steps: at least
    SMOOTH_NEWTON_STEPS)."""
    return config.scheme == "slices" and not (
        config.extrapolated_ends != "none" and config.hold_speed_mps > 0
        and config.implicit_newton >= SMOOTH_NEWTON_STEPS)


def smoothness_runs(problem: Problem, p, steps=SMOOTHNESS_STEPS) -> np.ndarray:
    """`one_at_a_time` at -s and +s for each relative step s: the % change of each output,
    shape (params, 2 steps, outputs), the columns (-s0, +s0, -s1, +s1, ...)."""
    return one_at_a_time(problem, p, [x for s in steps for x in (-s, s)])


def central_elasticities(problem: Problem, p, steps=SMOOTHNESS_STEPS,
                         runs: np.ndarray | None = None) -> np.ndarray:
    """The elasticities by central differences of the compiled outputs,
    (y(p (1 + s)) - y(p (1 - s))) / (2 s y(p)), for each relative step s, from
    `smoothness_runs` (`runs`, else run here): shape (steps, outputs, params), zero where
    y(p) = 0 (as `elasticities`). Where autodiff and these agree, the output is smooth at
    the scale an optimiser or a study steps; where they differ, the autodiff slope is the
    slope of one piece of a rough output."""
    change = (smoothness_runs(problem, p, steps) if runs is None else runs) / 100
    central = (change[:, 1::2] - change[:, 0::2]) / (2 * np.asarray(steps))[None, :, None]
    return central.transpose(1, 2, 0)


@dataclass(frozen=True)
class SlopeBreak:
    """A vertex of the profile where the bed's slope changes."""

    x_m: float
    above_deg: float  # the slope upslope of it
    below_deg: float  # and downslope


def slope_breaks(profile_x, profile_z, extend_m: float = 0.0,
                 min_change_deg: float = 0.1) -> list[SlopeBreak]:
    """The profile's interior vertices where its slope changes by more than
    `min_change_deg`, with the flat run-out of `extend_m` that `FlowPath.from_profile`
    appends after the last point."""
    x, z = np.asarray(profile_x, dtype=float), np.asarray(profile_z, dtype=float)
    if extend_m > 0:
        x, z = np.append(x, x[-1] + extend_m), np.append(z, z[-1])
    slope = np.degrees(np.arctan2(z[:-1] - z[1:], np.diff(x)))
    return [SlopeBreak(float(x[i]), float(slope[i - 1]), float(slope[i]))
            for i in range(1, len(x) - 1) if abs(slope[i] - slope[i - 1]) > min_change_deg]


def front_crosses_breaks(problem: Problem, p, runs: np.ndarray,
                         steps=SMOOTHNESS_STEPS) -> list[list[list[SlopeBreak]]]:
    """For each step s and free parameter: the profile's slope breaks that lie between the
    front's final positions at p (1 - s), p and p (1 + s) (from `smoothness_runs`). There
    the front stops on one slope on one side and on the other slope on the other side, and
    the runout (and what is entrained until the stop) responds differently either side: a
    central difference across it is not the autodiff slope of either side, and the reason
    is the profile's kink, not the numerics."""
    base = np.asarray(problem.compiled["outputs"](jnp.asarray(p, dtype=float)))
    k = OUTPUTS.index("runout_distance_m")
    front0 = float(np.asarray(problem.state0.x)[-1])
    profile = problem.scene.data["profile"]
    breaks = slope_breaks(profile["x_m"], profile["z_m"], profile["extend_m"])
    out = []
    for j in range(len(steps)):
        row = []
        for i in range(len(p)):
            fronts = front0 + base[k] * (1 + np.array([0.0, *runs[i, 2 * j:2 * j + 2, k]]) / 100)
            row.append([b for b in breaks if fronts.min() <= b.x_m <= fronts.max()])
        out.append(row)
    return out


def rough_elasticities(elast: np.ndarray, central: np.ndarray,
                       tolerance: float = SMOOTHNESS_TOLERANCE,
                       floor: float = SMOOTHNESS_FLOOR) -> np.ndarray:
    """Where an autodiff elasticity (outputs, params) and its central difference at each
    step (steps, outputs, params) disagree: |a - c| > tolerance max(|a|, |c|), unless both
    are below `floor` in size. Boolean, shape (steps, outputs, params)."""
    a = np.broadcast_to(elast, central.shape)
    big = np.maximum(np.abs(a), np.abs(central))
    return (np.abs(a - central) > tolerance * big) & (big >= floor)


def one_at_a_time(problem: Problem, p, steps=(-0.2, -0.1, 0.1, 0.2)) -> np.ndarray:
    """The thesis's study (§5.5, Fig. 5-7): percentage change of each output when one
    parameter is changed by each relative step. Shape (params, steps, outputs)."""
    run = problem.compiled["outputs"]
    p = np.asarray(p, dtype=float)
    base = np.asarray(run(jnp.asarray(p)))
    moved = [p * np.where(np.arange(len(p)) == i, 1 + s, 1.0) for i in range(len(p))
             for s in steps]
    ys = np.stack(list(map_on_cores(lambda q: np.asarray(run(jnp.asarray(q))), moved)))
    change = np.where(base != 0, 100 * (ys - base) / np.where(base != 0, base, 1), 0.0)
    return change.reshape(len(p), len(steps), len(base))


def misfit_of(problem: Problem, p) -> float:
    r = np.asarray(problem.compiled["residuals"](problem.to_z(np.asarray(p, dtype=float))))
    return float(0.5 * np.sum(r**2)) if r.size else math.nan
