"""Bayesian back-analysis: the posterior of a problem's free parameters by NUTS.

The log-posterior in the problem's unconstrained variables z (`Problem.to_p`) is

    log pi(z) = -1/2 sum r(z)^2 + sum_i [log prior_i(p_i(z)) + log |dp_i / dz_i|],

the misfit as a Gaussian likelihood (each residual is an observation's misfit over its
stated sd, the final volume in log), a prior per free key in user units, truncated to the
key's bounds by the transform, and the transform's log-Jacobian. Sampled with blackjax's
NUTS (Hoffman & Gelman 2014) after a warm-up that adapts the step size and either a dense
mass matrix in Stan's windows (`metric="adapted"`) or keeps the Gauss-Newton covariance as
the mass matrix (`metric="gauss-newton"`), several chains vmapped into one program. Two
samplers (`sample`): "surrogate", NUTS on a gradient-enhanced surrogate of the residuals
(`calibrate.surrogate`, `build_surrogate`) with every move accepted again by the solver's
exact log-posterior (`delayed_acceptance`); "solver", every leapfrog step's gradient from
the solver (`log_posterior`). Diagnostics are the rank-normalised split R-hat and bulk
effective sample size of Vehtari et al. (2021). docs/calibration.md says what each costs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cache, partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow._cores import available_cores
from jaxflow.distributions import Distribution, parse_assignments

from .ensemble import ENVELOPES, FIGURES, QUANTILES, finish_members, run_members
from .problem import Problem
from .surrogate import Surrogate, fit_surrogate, maximin, predict, whiten, whitening

METRICS = ("adapted", "gauss-newton")
SAMPLERS = ("surrogate", "solver")
RHAT_LIMIT = 1.05
ESS_LIMIT = 100.0
EXACT_ACCEPTANCE_LIMIT = 0.5  # of the surrogate's moves, below which `diagnose` says so


def parse_priors(items, free) -> dict[str, Distribution]:
    """`KEY=PRIOR` strings (the CLI's --prior) -> {key: Distribution}; every key must be free."""
    return parse_assignments(items, "--prior", free)


def check_priors(problem: Problem, priors: dict[str, Distribution]) -> dict[str, Distribution]:
    """Every free key's prior (uniform where none is given), checked against its bounds."""
    full = {}
    for k in problem.free:
        prior = priors.get(k, Distribution("uniform"))
        lo, hi = problem.bounds[k]
        if prior.kind in ("loguniform", "lognormal") and lo <= 0:
            raise ValueError(f"--prior {k}={prior}: needs bounds > 0, the key's are "
                             f"{lo:g}-{hi:g}")
        full[k] = prior
    for k in priors:
        if k not in problem.free:
            raise ValueError(f"--prior {k}: not a free key (free: {', '.join(problem.free)})")
    return full


def log_posterior(problem: Problem, priors: dict[str, Distribution]) -> Callable:
    """(z, observed) -> log pi(z) up to a constant (the module docstring's formula),
    differentiable in z. The likelihood and its gradient come from the problem's compiled
    forward-mode residual Jacobian (the gradient of -1/2 |r|^2 is -J^T r; the program the
    Levenberg-Marquardt fit runs) through `jax.pure_callback`, so a sampler's program holds
    no copy of the simulation and compiles in seconds. Under vmap (several chains) the
    points are evaluated one per thread, as many threads as cores: a vmapped simulation
    runs every step budget in full where one run skips the finished ones (`lax.cond` turns
    into a select), measured 47x slower for 4 points than one on the twin scene.

    The returned function counts the points it evaluates (`.counter.points`) and calls
    `.counter.monitor(points)` after each batch where one is set (a progress display)."""
    priors = check_priors(problem, priors)
    counter = _Counter()
    loglik = _log_likelihood(problem, counter)

    def logdensity(z, observed):
        return loglik(z, observed) + _log_prior_in_z(problem, priors, z)

    logdensity.counter = counter
    return logdensity


def _log_prior_in_z(problem: Problem, priors: dict[str, Distribution], z):
    """sum_i [log prior_i(p_i(z)) + log |dp_i / dz_i|]: the prior's density in z."""
    p = problem.to_p(z)
    prior = sum(priors[k].log_density(p[i]) for i, k in enumerate(problem.free))
    return prior + jnp.sum(problem.log_abs_dp_dz(z))


@dataclass
class _Counter:
    points: int = 0
    monitor: Callable | None = None


@cache
def _threads() -> ThreadPoolExecutor:
    """The solver's evaluations of a batch of points, one per thread, as many as cores."""
    return ThreadPoolExecutor(available_cores())


def _log_likelihood(problem: Problem, counter: _Counter) -> Callable:
    dim, n_obs = len(problem.free), len(problem.obs)
    jacobian = problem.compiled["residuals_and_jacobian_at"]
    threads = _threads()

    def host(z, value, sd):  # with a leading batch axis under vmap, or without
        # via NumPy: the callback's arrays are committed to a device, and committed inputs
        # would make the Jacobian's program compile again for them
        z, value, sd = np.asarray(z), np.asarray(value), np.asarray(sd)
        observed = (jnp.asarray(value.reshape(-1, n_obs)[0]),
                    jnp.asarray(sd.reshape(-1, n_obs)[0]))
        pairs = list(threads.map(lambda q: jax.device_get(jacobian(jnp.asarray(q), observed)),
                                 z.reshape(-1, dim)))
        counter.points += len(pairs)
        if counter.monitor is not None:
            counter.monitor(counter.points)
        r, jac = np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs])
        ll = -0.5 * np.sum(r**2, axis=-1)
        grad = -np.einsum("bo,bod->bd", r, jac)
        bad = ~(np.isfinite(ll) & np.all(np.isfinite(grad), axis=-1))
        ll, grad = np.where(bad, -np.inf, ll), np.where(bad[:, None], 0.0, grad)
        return ll.reshape(z.shape[:-1]), grad.reshape(z.shape)

    def call(z, observed):
        shapes = (jax.ShapeDtypeStruct(z.shape[:-1], z.dtype),
                  jax.ShapeDtypeStruct(z.shape, z.dtype))
        return jax.pure_callback(host, shapes, z, *observed, vmap_method="expand_dims")

    @jax.custom_vjp
    def loglik(z, observed):
        return call(z, observed)[0]

    def forward(z, observed):
        ll, grad = call(z, observed)
        return ll, (grad, observed)

    def backward(res, g):
        grad, observed = res
        return g * grad, jax.tree.map(jnp.zeros_like, observed)

    loglik.defvjp(forward, backward)
    return loglik


# --- the sampler ----------------------------------------------------------------------------
@dataclass
class Chains:
    """Post-warm-up draws of several chains and their sampler statistics."""

    positions: np.ndarray  # (chains, draws, dim), in the sampler's variables
    logdensity: np.ndarray  # (chains, draws)
    divergences: np.ndarray  # (chains,) divergent transitions after warm-up
    acceptance: np.ndarray  # (chains,) mean acceptance probability
    integration_steps: np.ndarray  # (chains,) mean leapfrog steps per draw
    step_size: np.ndarray  # (chains,)
    warmup: int  # adaptation steps per chain
    warmup_s: float
    sampling_s: float
    # (chains,) with `delayed_acceptance`: the share of the surrogate's moves that the
    # exact log-density kept; None for plain NUTS
    exact_acceptance: np.ndarray | None = None


def _warmup(logdensity, key, z0, inverse_mass_matrix, args, num_steps, depth, fixed_metric):
    """Stan's windowed warm-up from `inverse_mass_matrix`; or, with `fixed_metric`, the same
    engine on a schedule of fast steps only: the step size by dual averaging over the whole
    warm-up and the mass matrix never re-estimated."""
    import blackjax  # (imported where it samples: ~1 s that a fit does not need)

    target = lambda z: logdensity(z, *args)
    schedule = (lambda n: jnp.zeros((n, 2), dtype=int)) if fixed_metric else None
    adapt = blackjax.staged_adaptation(
        blackjax.nuts, target, metric="welford_dense",
        initial_inverse_mass_matrix=inverse_mass_matrix, schedule_fn=schedule,
        adaptation_info_fn=blackjax.adaptation.base.get_filter_adapt_info_fn(),
        max_num_doublings=depth)
    (state, parameters), _ = adapt.run(key, z0, num_steps=num_steps)
    return state, {k: parameters[k] for k in ("step_size", "inverse_mass_matrix")}


def _draws(logdensity, parameters, state, key, args, num_steps, depth):
    import blackjax

    kernel = blackjax.nuts(lambda z: logdensity(z, *args), **parameters,
                           max_num_doublings=depth)

    def one(state, key):
        state, info = kernel.step(key, state)
        return state, (state.position, state.logdensity, info.is_divergent,
                       info.acceptance_rate, info.num_integration_steps)

    return jax.lax.scan(one, state, jax.random.split(key, num_steps))


@partial(jax.jit, static_argnames=("logdensity", "num_steps", "depth", "fixed_metric"))
def _warmup_chains(logdensity, keys, z0, inverse_mass_matrix, args, num_steps, depth,
                   fixed_metric):
    return jax.vmap(lambda k, z: _warmup(logdensity, k, z, inverse_mass_matrix, args,
                                         num_steps, depth, fixed_metric))(keys, z0)


@partial(jax.jit, static_argnames=("logdensity", "num_steps", "depth"))
def _draw_chains(logdensity, parameters, states, keys, args, num_steps, depth):
    return jax.vmap(lambda p, s, k: _draws(logdensity, p, s, k, args, num_steps, depth))(
        parameters, states, keys)


def nuts(logdensity: Callable, z0, *, warmup: int, draws: int, seed: int = 0, args=(),
         inverse_mass_matrix=None, fixed_metric: bool = False, max_tree_depth: int = 8,
         chunks: int = 10, progress: Callable | None = None) -> Chains:
    """NUTS chains from the starting points `z0` (chains x dim) on `logdensity(z, *args)`
    (a function made once and reused: the compiled programs are keyed by it): a warm-up
    of `warmup` steps (`_warmup`), then `draws` per chain in `chunks` equal compiled pieces
    (`progress(done_fraction)` after each). A trajectory doubles at most `max_tree_depth`
    times (2^depth - 1 leapfrog steps). `fixed_metric`: keep `inverse_mass_matrix` through
    the warm-up and adapt the step size only (`_warmup`)."""
    z0 = jnp.asarray(z0, dtype=float)
    n_chains, dim = z0.shape
    imm = jnp.eye(dim) if inverse_mass_matrix is None else jnp.asarray(inverse_mass_matrix)
    key_warm, key_draw = jax.random.split(jax.random.key(seed))
    t0 = time.perf_counter()
    states, parameters = _warmup_chains(logdensity, jax.random.split(key_warm, n_chains), z0,
                                        imm, args, warmup, max_tree_depth,
                                        bool(fixed_metric))
    jax.block_until_ready(states)
    t1 = time.perf_counter()
    chunks = max(1, min(chunks, draws))
    per = -(-draws // chunks)
    pieces = []
    for c, key in enumerate(jax.random.split(key_draw, chunks)):
        states, out = _draw_chains(logdensity, parameters, states,
                                   jax.random.split(key, n_chains), args, per,
                                   max_tree_depth)
        pieces.append(jax.device_get(out))
        if progress is not None:
            progress((c + 1) / chunks)
    t2 = time.perf_counter()
    pos, logd, div, acc, steps = (np.concatenate([p[i] for p in pieces], axis=1)[:, :draws]
                                  for i in range(5))
    return Chains(pos, logd, div.sum(axis=1), acc.mean(axis=1), steps.mean(axis=1),
                  np.asarray(parameters["step_size"]), warmup, t1 - t0, t2 - t1)


@partial(jax.jit, static_argnames=("logdensity", "depth"))
def _step_chains(logdensity, parameters, states, keys, args, depth):
    import blackjax

    def one(p, state, key):
        return blackjax.nuts(lambda z: logdensity(z, *args), **p,
                             max_num_doublings=depth).step(key, state)

    return jax.vmap(one)(parameters, states, keys)


def delayed_acceptance(surrogate: Callable, exact: Callable, z0, *, warmup: int, draws: int,
                       seed: int = 0, args=(), inverse_mass_matrix=None,
                       fixed_metric: bool = False, max_tree_depth: int = 8,
                       progress: Callable | None = None) -> Chains:
    """NUTS on a cheap `surrogate(z, *args)` of the log-density, each transition accepted
    a second time by the `exact` one (Christen & Fox 2005, "Markov chain Monte Carlo using
    an approximation", J. Comput. Graph. Stat. 14: 795-810): a move z -> z' that NUTS made
    on the surrogate is kept with probability

        min(1, [pi(z') pi_s(z)] / [pi(z) pi_s(z')]),

    else the chain stays at z. NUTS is reversible with respect to pi_s, so the composite
    kernel is reversible with respect to pi: the draws are the exact posterior's, whatever
    the surrogate's error, which shows only in the second stage's acceptance rate
    (`Chains.exact_acceptance`, of the moves NUTS made). The warm-up (`_warmup`) runs on
    the surrogate alone and is finished before any draw is kept. `exact(zs)`: a host
    function, (k, dim) NumPy -> (k,) log pi, -inf where it cannot be evaluated; it is
    called once per draw for the chains that moved. `progress(done_fraction)` after every draw."""
    z0 = jnp.asarray(z0, dtype=float)
    n_chains, dim = z0.shape
    imm = jnp.eye(dim) if inverse_mass_matrix is None else jnp.asarray(inverse_mass_matrix)
    key_warm, key_draw = jax.random.split(jax.random.key(seed))
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    states, parameters = _warmup_chains(surrogate, jax.random.split(key_warm, n_chains), z0,
                                        imm, args, warmup, max_tree_depth,
                                        bool(fixed_metric))
    states = jax.device_get(states)
    t1 = time.perf_counter()
    log_exact = np.asarray(exact(np.asarray(states.position)), dtype=float)
    out = {k: np.zeros((n_chains, draws) + tail) for k, tail in
           (("pos", (dim,)), ("logd", ()), ("div", ()), ("acc", ()), ("steps", ()),
            ("moved", ()), ("kept", ()))}
    for i, key in enumerate(jax.random.split(key_draw, draws)):
        new, info = jax.device_get(_step_chains(surrogate, parameters, states,
                                                jax.random.split(key, n_chains), args,
                                                max_tree_depth))
        moved = np.any(new.position != states.position, axis=1)
        keep = np.zeros(n_chains, dtype=bool)
        if moved.any():
            proposed = np.asarray(exact(np.asarray(new.position)[moved]), dtype=float)
            with np.errstate(invalid="ignore"):  # -inf - -inf: neither point evaluates
                log_a = (proposed - log_exact[moved]) - (
                    np.asarray(new.logdensity)[moved] - np.asarray(states.logdensity)[moved])
            keep[moved] = np.log(rng.uniform(size=moved.sum())) < np.nan_to_num(
                log_a, nan=-np.inf)
            log_exact[np.flatnonzero(moved)[keep[moved]]] = proposed[keep[moved]]
        states = jax.tree.map(
            lambda a, b: np.where(keep.reshape((-1,) + (1,) * (np.ndim(a) - 1)), a, b),
            new, states)
        out["pos"][:, i], out["logd"][:, i] = states.position, log_exact
        out["div"][:, i], out["acc"][:, i] = info.is_divergent, info.acceptance_rate
        out["steps"][:, i] = info.num_integration_steps
        out["moved"][:, i], out["kept"][:, i] = moved, keep
        if progress is not None:
            progress((i + 1) / draws)
    t2 = time.perf_counter()
    return Chains(out["pos"], out["logd"], out["div"].sum(axis=1), out["acc"].mean(axis=1),
                  out["steps"].mean(axis=1), np.asarray(parameters["step_size"]), warmup,
                  t1 - t0, t2 - t1,
                  exact_acceptance=out["kept"].sum(axis=1) / np.maximum(
                      out["moved"].sum(axis=1), 1))


def rhat_and_ess(draws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank-normalised split R-hat and bulk ESS per dimension of (chains, draws, dim)."""
    with jax.numpy_rank_promotion("allow"):  # blackjax's diagnostics broadcast implicitly
        rhat, ess = _diagnostics(jnp.asarray(draws))
    return np.atleast_1d(np.asarray(rhat)), np.atleast_1d(np.asarray(ess))


@jax.jit
def _diagnostics(x):
    import blackjax

    return blackjax.rhat(x), blackjax.ess_bulk(x)


# --- a problem's posterior ------------------------------------------------------------------
@dataclass
class Posterior:
    free: tuple[str, ...]
    priors: dict[str, Distribution]
    samples_p: np.ndarray  # (chains, draws, n_free), user units
    chains: Chains
    rhat: np.ndarray
    ess: np.ndarray
    notes: list = field(default_factory=list)
    time_s: float = 0.0
    points: int = 0  # the solver's Jacobians (all chains, warm-up or design included)
    metric: str = "adapted"  # the warm-up's mass matrix (`sample`)
    sampler: str = "solver"  # `sample`'s
    runs: int = 0  # forward runs of the second stage (sampler "surrogate")
    surrogate: dict | None = None  # what `build_surrogate`'s design did

    @property
    def flat(self) -> np.ndarray:
        """(chains * draws, n_free): every post-warm-up draw."""
        return self.samples_p.reshape(-1, self.samples_p.shape[-1])

    def summary(self) -> dict:
        out = {}
        for i, k in enumerate(self.free):
            x = self.flat[:, i]
            q05, q50, q95 = np.quantile(x, [0.05, 0.5, 0.95])
            out[k] = {"mean": float(x.mean()), "sd": float(x.std(ddof=1)), "q05": float(q05),
                      "q50": float(q50), "q95": float(q95), "rhat": float(self.rhat[i]),
                      "ess": float(self.ess[i])}
        return out


def _starts(problem: Problem, start_p, cov_p, n_chains: int, seed: int):
    """Chain starts in z: the optimum and draws from its Gauss-Newton covariance (inside
    the bounds), or small jitter around it where the covariance is not finite; and the
    covariance in z as the warm-up's first inverse mass matrix (identity if not finite)."""
    z_best = np.asarray(problem.to_z(start_p))
    rng = np.random.default_rng(seed)
    dz = np.asarray(problem.dp_dz(jnp.asarray(z_best)))
    cov_z = None
    if cov_p is not None and np.all(np.isfinite(cov_p)):
        cov_z = np.asarray(cov_p) / np.outer(dz, dz)
        try:
            np.linalg.cholesky(cov_z)
        except np.linalg.LinAlgError:
            cov_z = None
    starts = [z_best]
    for _ in range(n_chains - 1):
        if cov_z is not None:
            p = np.asarray(start_p) + rng.multivariate_normal(np.zeros(len(z_best)), cov_p)
            starts.append(np.asarray(problem.to_z(p)))
        else:
            starts.append(z_best + 0.1 * rng.standard_normal(len(z_best)))
    return np.stack(starts), cov_z


def sample(problem: Problem, start_p, cov_p=None, *, priors: dict[str, Distribution] | None = None,
           chains: int = 4, warmup: int = 200, draws: int = 250, seed: int = 0,
           max_tree_depth: int = 6, metric: str = "adapted", sampler: str = "surrogate",
           progress: Callable | None = None,
           warmup_progress: Callable | None = None) -> Posterior:
    """The posterior of `problem`'s free parameters: `chains` NUTS chains started at
    `start_p` (user units; the Levenberg-Marquardt optimum) and around it by its Gauss-Newton
    covariance `cov_p`, `warmup` adaptation steps and `draws` draws per chain. The warm-up's
    first mass matrix is that covariance in z (the identity where it is not finite);
    `metric` "adapted" re-estimates it in Stan's windows, "gauss-newton" keeps it and
    adapts the step size only (refused without a finite covariance).
    `sampler` "surrogate": NUTS on a surrogate of the residuals fitted to the solver's
    Jacobians (`build_surrogate`), every move accepted again by the solver's exact
    log-posterior (`delayed_acceptance`, one forward run per chain and draw); "solver":
    NUTS with every leapfrog step's gradient from the solver (`log_posterior`).
    `warmup_progress(points)`: the Jacobians evaluated so far (the solver's warm-up, or the
    surrogate's design); `progress(fraction)`: the draws done."""
    if sampler not in SAMPLERS:
        raise ValueError(f"--sampler: {sampler!r} is not one of {', '.join(SAMPLERS)}")
    if chains < 2:
        raise ValueError("--chains: at least 2 chains are needed for R-hat")
    if warmup < 10 or draws < 4:
        raise ValueError("--warmup must be >= 10 and --samples >= 4 per chain")
    if metric not in METRICS:
        raise ValueError(f"--metric: {metric!r} is not one of {', '.join(METRICS)}")
    priors = check_priors(problem, priors or {})
    t0 = time.perf_counter()
    z0, cov_z = _starts(problem, start_p, cov_p, chains, seed)
    if metric == "gauss-newton" and cov_z is None:
        raise ValueError("--metric gauss-newton: the Gauss-Newton covariance at the optimum "
                         "is not finite and positive definite (a parameter the observations "
                         "do not pin); use --metric adapted")
    if sampler == "surrogate":
        return _sample_surrogate(problem, priors, z0, cov_z, t0, chains=chains,
                                 warmup=warmup, draws=draws, seed=seed,
                                 max_tree_depth=max_tree_depth, metric=metric,
                                 progress=progress, warmup_progress=warmup_progress)
    logdensity = _log_posterior_of(problem, priors)
    counter = logdensity.counter
    first = counter.points
    counter.monitor = None if warmup_progress is None else (
        lambda n: warmup_progress(n - first))

    def draws_progress(fraction):
        counter.monitor = None
        if progress is not None:
            progress(fraction)

    try:
        ch = nuts(logdensity, z0, warmup=warmup, draws=draws, seed=seed,
                  args=(problem.observed,), inverse_mass_matrix=cov_z,
                  fixed_metric=metric == "gauss-newton",
                  max_tree_depth=max_tree_depth, progress=draws_progress)
    finally:
        counter.monitor = None
    samples_p = np.asarray(_to_p_program(problem)(jnp.asarray(ch.positions)))
    rhat, ess = rhat_and_ess(samples_p)
    post = Posterior(problem.free, priors, samples_p, ch, rhat, ess,
                     time_s=time.perf_counter() - t0, points=counter.points - first,
                     metric=metric, sampler="solver")
    post.notes = diagnose(post)
    return post


# --- the surrogate sampler ------------------------------------------------------------------
N_DESIGN_MAX = 80  # the surrogate's points are padded to this many (one compiled sampler)
TOLERANCE, RELEVANT = 0.5, 12.0  # of the design's log-likelihood errors (`_Design.add`)
REFINE_ROUNDS, REFINE_WARMUP, REFINE_DRAWS = 3, 50, 25  # `_sample_surrogate`
# NUTS moves on pi_s^(1/T): a proposal wider than the surrogate's posterior, so that where
# the surrogate is too narrow the chains are not held (the second stage keeps it exact)
PROPOSAL_TEMPERATURE = 1.5
DESIGN_TEMPERATURE = 2.0  # the design's draws are of pi_s^(1/T): a wider region than pi's
Z_LIMIT = 15.0  # design points beyond |z| of this (p within ~3e-7 of a bound) are not taken
_SURROGATE_DENSITIES: dict = {}


def _surrogate_log_posterior(problem: Problem, priors: dict[str, Distribution]) -> Callable:
    """(z, arrays, temperature) -> log pi_s(z) / temperature: the log-posterior with the
    residuals from the surrogate (`calibrate.surrogate.predict`). One function per free
    keys, bounds and priors (all it reads of the problem), so twins and repeated runs share
    its compiled samplers."""
    key = (problem.free, tuple(problem.bounds[k] for k in problem.free),
           tuple((k, str(v)) for k, v in priors.items()))
    if key not in _SURROGATE_DENSITIES:
        def logdensity(z, arrays, temperature):
            r = predict(arrays, z)
            return (-0.5 * jnp.sum(r**2) + _log_prior_in_z(problem, priors, z)) / temperature

        _SURROGATE_DENSITIES[key] = logdensity
    return _SURROGATE_DENSITIES[key]


class _Solver:
    """The solver's side of the surrogate sampler: residuals with their Jacobians at the
    design points, and the exact log-posterior (forward runs only) for the second stage;
    each batch on as many threads as cores. Counts both."""

    def __init__(self, problem: Problem, priors: dict[str, Distribution]):
        self.problem, self.jacobians, self.runs = problem, 0, 0
        self.threads = _threads()
        self.log_prior = jax.jit(lambda z: _log_prior_in_z(problem, priors, z))

    def residuals_and_jacobians(self, zs):
        jac = self.problem.compiled["residuals_and_jacobian"]
        pairs = list(self.threads.map(lambda z: jax.device_get(jac(jnp.asarray(z))), zs))
        self.jacobians += len(pairs)
        r, j = np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs])
        good = np.all(np.isfinite(r), axis=1) & np.all(np.isfinite(j), axis=(1, 2))
        return r, j, good

    def log_posterior(self, zs):
        res = self.problem.compiled["residuals"]
        rs = np.stack(list(self.threads.map(lambda z: np.asarray(res(jnp.asarray(z))), zs)))
        self.runs += len(rs)
        ll = -0.5 * np.sum(rs**2, axis=1)
        prior = np.array([float(self.log_prior(jnp.asarray(z))) for z in zs])
        out = ll + prior
        return np.where(np.isfinite(out), out, -np.inf)


class _Design:
    """The surrogate's design: the points with the solver's residuals and Jacobians, and
    the surrogate fitted to them (`calibrate.surrogate`) in the coordinates of `chol`."""

    def __init__(self, solver: _Solver, centre, chol):
        self.solver, self.centre, self.chol = solver, np.asarray(centre, float), chol
        dim = self.centre.size
        self.z, self.r = np.zeros((0, dim)), np.zeros((0, len(solver.problem.obs)))
        self.jac = np.zeros((0, len(solver.problem.obs), dim))
        self.errors: list = []  # per round: |log-likelihood - its prediction| at the new points
        self.surrogate: Surrogate | None = None

    def add(self, new_z) -> bool:
        """Evaluate the solver at `new_z`, record the surrogate's errors there, refit. True
        when every new point where the solver or the surrogate put the log-likelihood within
        `RELEVANT` of the best one met was predicted within `TOLERANCE`, and one was."""
        new_z = np.asarray(new_z, float)
        r, jac, good = self.solver.residuals_and_jacobians(new_z)
        exact = np.where(good, -0.5 * np.sum(r**2, axis=1), -np.inf)
        settled = False
        if self.surrogate is not None:
            predicted = -0.5 * np.sum(np.stack([np.asarray(self.surrogate(jnp.asarray(q)))
                                                for q in new_z]) ** 2, axis=1)
            err = np.where(good, np.abs(exact - predicted), np.inf)
            self.errors.append(err.tolist())
            top = max(np.max(exact), np.max(-0.5 * np.sum(self.r**2, axis=1)))
            near = np.maximum(exact, predicted) >= top - RELEVANT
            settled = bool(near.any() and np.all(err[near] < TOLERANCE))
        self.z, self.r = np.concatenate([self.z, new_z[good]]), np.concatenate([self.r, r[good]])
        self.jac = np.concatenate([self.jac, jac[good]])
        self.surrogate = fit_surrogate(self.z, self.r, self.jac, self.centre, self.chol)
        return settled

    def pick(self, candidates, k: int) -> np.ndarray:
        """Up to k of `candidates` (z) to add, no more than N_DESIGN_MAX holds: inside
        Z_LIMIT, space-filling (`maximin`)."""
        cand = np.asarray(candidates, float).reshape(-1, self.centre.size)
        cand = cand[np.all(np.abs(cand) <= Z_LIMIT, axis=1)]
        k = min(k, N_DESIGN_MAX - self.z.shape[0])
        return cand[maximin(whiten(cand, self.centre, self.chol), self.surrogate.x, k)]

    def info(self) -> dict:
        return {"design_points": int(self.z.shape[0]), "rounds": len(self.errors),
                "log_likelihood_errors": self.errors, "tolerance": TOLERANCE,
                "lengths": self.surrogate.length.tolist(),
                "nuggets": self.surrogate.nugget.tolist()}


def build_surrogate(problem: Problem, priors: dict[str, Distribution], solver: _Solver,
                    z_best, cov_z, *, rounds: int = 10, batch: int = 4, seed: int = 0,
                    progress: Callable | None = None) -> tuple[_Design, np.ndarray]:
    """The surrogate of the residuals from the solver's values and Jacobians at a design
    that follows the posterior: the optimum and 2 x dim points one sd from it along the
    principal axes of `cov_z` (clipped, `whitening`, which also sets the surrogate's
    coordinates); then rounds of `batch` points, each picked (`_Design.pick`) from NUTS
    draws of the current surrogate's posterior tempered by DESIGN_TEMPERATURE, until a
    round's new points were predicted well (`_Design.add`; after 2 rounds at least), or
    after `rounds`, or when the draws add no point. Returns the design and the last
    round's tempered draws (a spread of starts)."""
    dim = len(problem.free)
    z_best = np.asarray(z_best, dtype=float)
    chol = whitening(np.eye(dim) if cov_z is None else cov_z)
    w, v = np.linalg.eigh(chol @ chol.T)
    axes = (v * np.sqrt(w)).T
    design = _Design(solver, z_best, chol)
    design.add(np.concatenate([z_best[None], z_best + axes, z_best - axes]))
    if not design.z.shape[0] or not np.allclose(design.z[0], z_best):
        raise ValueError("the solver's residuals are not finite at the optimum")
    logd = _surrogate_log_posterior(problem, priors)
    cand = z_best[None]
    for k in range(rounds):
        if design.z.shape[0] + batch > N_DESIGN_MAX - REFINE_ROUNDS * batch:
            break
        ch = nuts(logd, np.stack([z_best, z_best]), warmup=100, draws=100, seed=seed + k,
                  args=(design.surrogate.arrays(N_DESIGN_MAX), DESIGN_TEMPERATURE),
                  inverse_mass_matrix=chol @ chol.T, max_tree_depth=6, chunks=1)
        cand = ch.positions.reshape(-1, dim)
        new_z = design.pick(cand, batch)
        if not new_z.size:
            break
        settled = design.add(new_z)
        if progress is not None:
            progress(solver.jacobians)
        if k >= 1 and settled:
            break
    return design, cand


def _sample_surrogate(problem, priors, z0, cov_z, t0, *, chains, warmup, draws, seed,
                      max_tree_depth, metric, progress, warmup_progress) -> Posterior:
    """`sample`'s sampler "surrogate": the design (`build_surrogate`); REFINE_ROUNDS
    short delayed-acceptance runs whose chains' points, where the solver's posterior takes
    them, are added to the design (their draws are discarded); then the warm-up on the
    final surrogate and the draws by `delayed_acceptance`."""
    solver = _Solver(problem, priors)
    design, spread = build_surrogate(problem, priors, solver, z0[0], cov_z, seed=seed,
                                     progress=warmup_progress)
    logd = _surrogate_log_posterior(problem, priors)
    scale = design.chol @ design.chol.T
    wide = np.cov(spread.T) / DESIGN_TEMPERATURE if len(spread) > chains else None
    if (metric == "adapted" and wide is not None and np.all(np.isfinite(wide))
            and np.linalg.eigvalsh(np.linalg.solve(design.chol, np.linalg.solve(
                design.chol, wide).T)).min() > 1e-2):
        # start from the design's last (tempered) draws, spread over the surrogate's
        # posterior, and from their covariance untempered as the first mass matrix
        z0 = spread[np.linspace(0, len(spread) - 1, chains).astype(int)]
        cov_z = wide
    elif metric == "adapted":
        cov_z = scale  # the draws did not spread: the (clipped) Gauss-Newton scale
    run = partial(delayed_acceptance, logd, solver.log_posterior,
                  inverse_mass_matrix=cov_z, fixed_metric=metric == "gauss-newton",
                  max_tree_depth=max_tree_depth)
    for k in range(REFINE_ROUNDS):
        ch = run(z0, warmup=REFINE_WARMUP, draws=REFINE_DRAWS, seed=seed + 100 + k,
                 args=(design.surrogate.arrays(N_DESIGN_MAX), PROPOSAL_TEMPERATURE))
        z0 = ch.positions[:, -1]
        new_z = design.pick(ch.positions, chains)
        if not new_z.size:
            break
        design.add(new_z)
        if warmup_progress is not None:
            warmup_progress(solver.jacobians)
    ch = run(z0, warmup=warmup, draws=draws, seed=seed,
             args=(design.surrogate.arrays(N_DESIGN_MAX), PROPOSAL_TEMPERATURE),
             progress=progress)
    samples_p = np.asarray(_to_p_program(problem)(jnp.asarray(ch.positions)))
    rhat, ess = rhat_and_ess(samples_p)
    post = Posterior(problem.free, priors, samples_p, ch, rhat, ess,
                     time_s=time.perf_counter() - t0, points=solver.jacobians, metric=metric,
                     sampler="surrogate", runs=solver.runs, surrogate=design.info())
    post.notes = diagnose(post)
    return post


def _to_p_program(problem: Problem):
    """`to_p` over (chains, draws, dim), compiled once per problem."""
    if "_to_p_draws" not in problem.__dict__:
        problem._to_p_draws = jax.jit(jax.vmap(jax.vmap(problem.to_p)))
    return problem._to_p_draws


def _log_posterior_of(problem: Problem, priors: dict[str, Distribution]):
    """One log-posterior function per (problem, priors), so repeated samples of a problem
    reuse the sampler's compiled programs."""
    cache = problem.__dict__.setdefault("_log_posteriors", {})
    key = tuple((k, str(v)) for k, v in priors.items())
    if key not in cache:
        cache[key] = log_posterior(problem, priors)
    return cache[key]


def diagnose(post: Posterior) -> list[str]:
    """Plain-words warnings: chains that have not mixed, divergences, few effective draws."""
    notes = []
    bad = [f"{k} (R-hat {r:.3f})" for k, r in zip(post.free, post.rhat, strict=True)
           if not r <= RHAT_LIMIT]
    if bad:
        notes.append(f"The chains have not converged to one distribution: {', '.join(bad)} "
                     f"above {RHAT_LIMIT}. Do not use these draws; sample longer (--warmup, "
                     "--samples) or look for separate modes in the trace plot.")
    n_div = int(post.chains.divergences.sum())
    if n_div:
        notes.append(f"{n_div} divergent transitions after warm-up (per chain: "
                     f"{', '.join(str(int(d)) for d in post.chains.divergences)}): the sampler "
                     "met curvature it could not follow, so regions of the posterior may be "
                     "missed.")
    acc = post.chains.exact_acceptance
    if acc is not None and np.any(acc < EXACT_ACCEPTANCE_LIMIT):
        notes.append(f"The solver accepted only {', '.join(f'{a:.2f}' for a in acc)} of the "
                     "surrogate's moves per chain: the surrogate is poor where the chains "
                     "went, so they mix slowly (the draws are still the exact posterior's; "
                     "sample longer, or use --sampler solver).")
    low = [f"{k} ({e:.0f})" for k, e in zip(post.free, post.ess, strict=True)
           if not e >= ESS_LIMIT]
    if low:
        notes.append(f"Few effective draws: {', '.join(low)} below {ESS_LIMIT:.0f}; the "
                     "quantiles are rough.")
    return notes


# A direction of the draws, by its posterior sd over the prior's along it: pinned below
# PINNED_RATIO, narrowed below PRIOR_RATIO, left to the prior from there on.
PINNED_RATIO, PRIOR_RATIO = 0.5, 0.9


def pinned_word(ratio: float) -> str:
    return ("Pinned" if ratio < PINNED_RATIO else "Narrowed" if ratio < PRIOR_RATIO
            else "Left to the prior")


def prior_draws(priors: dict[str, Distribution], bounds: dict[str, tuple[float, float]],
                n: int, seed: int = 0) -> np.ndarray:
    """(n, keys) independent draws of each key's prior truncated to its bounds (as the
    log-posterior truncates it), in user units: by rejection."""
    rng = np.random.default_rng(seed)
    cols = []
    for k, prior in priors.items():
        lo, hi = bounds[k]
        if prior.kind in ("uniform", "loguniform"):
            cols.append(Distribution(prior.kind, (lo, hi)).draw(rng, n))
            continue
        kept = np.empty(0)
        for _ in range(1000):
            x = prior.draw(rng, n)
            kept = np.concatenate([kept, x[(x >= lo) & (x <= hi)]])
            if kept.size >= n:
                break
        else:
            raise ValueError(f"--prior {k}={prior}: hardly any of its mass lies in the "
                             f"key's bounds {lo:g}-{hi:g}")
        cols.append(kept[:n])
    return np.stack(cols, axis=1)


def pinned_combinations(free, draws_p, priors: dict[str, Distribution],
                        bounds: dict[str, tuple[float, float]]) -> list[str]:
    """What the observations pin and what they leave to the prior. The eigen-directions of
    the posterior covariance of ln p (the units cancel; draws_p: (draws, keys) in user
    units), narrowest first, each as a combination of the free keys with its posterior sd
    and that sd over the prior's sd along the same direction (the truncated priors'
    covariance of ln p, `prior_draws`), named by `pinned_word`: pinned where the
    observations narrowed it more than twofold."""
    x = np.log(np.abs(np.asarray(draws_p)))
    if x.shape[1] < 2:
        return []
    w, v = np.linalg.eigh(np.cov(x.T))
    prior_cov = np.cov(np.log(np.abs(prior_draws({k: priors[k] for k in free}, bounds,
                                                 20000))).T)
    lines, n_pinned = [], 0
    for k in range(len(w)):
        c = v[:, k] * np.sign(v[np.argmax(np.abs(v[:, k])), k])  # its largest term positive
        terms = [(c[i], f"ln({free[i]})") for i in range(len(w)) if abs(c[i]) > 0.1]
        combo = " ".join(f"{'−' if a < 0 else '+'} {abs(a):.2f}·{t}" for a, t in terms)
        combo = combo[2:] if combo.startswith("+ ") else "−" + combo[2:]
        sd = np.sqrt(max(w[k], 0.0))
        ratio = sd / max(np.sqrt(max(v[:, k] @ prior_cov @ v[:, k], 0.0)), 1e-300)
        n_pinned += ratio < PINNED_RATIO
        lines.append(f"{pinned_word(ratio)}: {combo} (posterior sd {sd:.3g} in ln units, "
                     f"{ratio:.2f} of the prior's).")
    return [f"The observations pin {n_pinned} of the {len(w)} combinations of the free keys "
            f"(posterior sd below {PINNED_RATIO:g} of the prior's), narrowest first:"] + lines


def posterior_correlation(draws_p) -> np.ndarray:
    """The correlation matrix of the draws (draws, keys), in user units."""
    return np.atleast_2d(np.corrcoef(np.asarray(draws_p).T))


def local_view(problem: Problem, p, steps=(-0.2, -0.1, 0.1, 0.2)) -> dict:
    """What the local methods say at p, to set beside a posterior: the Gauss-Newton
    covariance (`calibrate.laplace`: standard errors, correlation, notes) and the thesis's
    one-at-a-time study (`calibrate.one_at_a_time`: % change of each output, OUTPUTS, per
    relative step of each free key). Non-finite entries (an undetermined direction) are
    None."""
    from .fit import laplace, one_at_a_time
    from .problem import OUTPUTS

    p = np.asarray(p, dtype=float)
    unc = laplace(problem, p, linearity_check=False)
    finite = lambda a: np.where(np.isfinite(a), a, np.nan).tolist()
    oat = one_at_a_time(problem, p, steps)
    return {"free": list(problem.free), "p": p.tolist(),
            "laplace": {"standard_errors": finite(unc.standard_errors),
                        "correlation": finite(unc.correlation),
                        "identifiable": unc.identifiable, "notes": unc.notes},
            "one_at_a_time": {"steps": list(steps), "outputs": list(OUTPUTS),
                              "percent_change": oat.tolist()}}


# --- posterior predictive -------------------------------------------------------------------
@dataclass
class Predictive:
    draws_used: int
    observations: dict  # label -> {q05, q50, q95, observed, sd}
    figures: dict  # FIGURES key -> {q05, q50, q95}
    x_cells_m: np.ndarray
    envelopes: dict  # ENVELOPES key -> (3, cells): the 5/50/95 % quantile per cell
    unfinished: int = 0  # draws whose run ran out of its step budget, doubled 4 times


def predictive(problem: Problem, post: Posterior, *, max_draws: int = 100,
               progress: Callable | None = None) -> Predictive:
    """The posterior predictive: every observation's and every FIGURES' 5/50/95 % quantiles,
    and the envelopes along the profile, from up to `max_draws` draws spread evenly over
    the chains (run as an ensemble's members, `ensemble.run_members`)."""
    flat = post.flat
    pick = np.unique(np.linspace(0, len(flat) - 1, min(max_draws, len(flat))).astype(int))
    m, _ = finish_members(problem, run_members(problem, flat[pick], progress=progress))
    q = lambda a: np.quantile(a, QUANTILES, axis=0)
    qo, qf, qc = q(m.observations), q(m.figures), q(m.cells)
    names = ("q05", "q50", "q95")
    return Predictive(
        len(pick),
        {o.label: dict(zip(names, map(float, qo[:, j]), strict=True)) | {
            "observed": o.value, "sd": o.sd} for j, o in enumerate(problem.obs)},
        {k: dict(zip(names, map(float, qf[:, j]), strict=True)) for j, k in enumerate(FIGURES)},
        np.asarray(problem.path.x_centres),
        {k: qc[:, j] for j, k in enumerate(ENVELOPES)}, int(np.sum(m.unfinished)))
