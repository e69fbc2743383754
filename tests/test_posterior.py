"""The posterior sampler on problems with a known answer, and the refusals of bad priors.
(The log-posterior of a scene and `jaxflow posterior` are checked in test_calibrate.py,
where the twin scene's compiled programs are shared.)"""

import re

import jax.numpy as jnp
import numpy as np
import pytest

from calibrate import posterior as po
from jaxflow.distributions import parse_distribution


def test_nuts_recovers_a_linear_gaussian_posterior():
    """y = A theta + noise (sd sigma), flat prior: the posterior is normal with mean
    (A^T A)^-1 A^T y and covariance sigma^2 (A^T A)^-1. Four chains from scattered starts;
    the sample mean within 4 Monte Carlo standard errors (sd / sqrt(ESS)) and the
    covariance within 15 %."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(12, 3)) * np.array([1.0, 0.3, 2.0])
    a[:, 1] += 0.8 * a[:, 0]  # correlated parameters
    sigma = 0.5
    y = a @ np.array([1.0, -2.0, 0.5]) + sigma * rng.normal(size=12)
    cov = sigma**2 * np.linalg.inv(a.T @ a)
    mean = np.linalg.solve(a.T @ a, a.T @ y)
    aj, yj = jnp.asarray(a), jnp.asarray(y)
    ch = po.nuts(lambda z, s: -0.5 * jnp.sum(((aj @ z - yj) / s) ** 2),
                 mean + rng.normal(size=(4, 3)), warmup=200, draws=400, seed=1,
                 args=(sigma,))
    x = ch.positions.reshape(-1, 3)
    rhat, ess = po.rhat_and_ess(ch.positions)
    assert np.all(rhat < 1.02) and np.all(ess > 300)
    assert ch.divergences.sum() == 0
    mc_se = np.sqrt(np.diag(cov) / ess)
    assert np.all(np.abs(x.mean(axis=0) - mean) < 4 * mc_se)
    np.testing.assert_allclose(np.cov(x.T), cov, rtol=0.15, atol=0.15 * np.sqrt(
        np.outer(np.diag(cov), np.diag(cov))).max())


def test_a_short_warmup_with_a_kept_metric():
    """The exact covariance kept as the mass matrix (`fixed_metric`): a 30-step warm-up
    that tunes the step size only recovers a strongly correlated linear-Gaussian posterior
    (Stan's windows would re-estimate a dense 3x3 matrix from ~20 draws and tune the final
    step size over 3 steps)."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(10, 3)) * np.array([1.0, 0.1, 5.0])
    a[:, 1] += 0.9 * a[:, 0]
    cov = np.linalg.inv(a.T @ a)
    aj = jnp.asarray(a)
    ch = po.nuts(lambda z: -0.5 * jnp.sum((aj @ z) ** 2),
                 rng.multivariate_normal(np.zeros(3), cov, size=2), warmup=30, draws=1000,
                 seed=2, inverse_mass_matrix=cov, fixed_metric=True)
    rhat, ess = po.rhat_and_ess(ch.positions)
    assert np.all(rhat < 1.03) and np.all(ess > 300)
    assert np.all(ch.acceptance > 0.6)
    x = ch.positions.reshape(-1, 3)
    scale = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    np.testing.assert_allclose(np.cov(x.T) / scale, cov / scale, atol=0.15)


def test_rhat_flags_chains_that_disagree():
    """Two chains stuck in different places: R-hat far above 1.05, and `diagnose` says so."""
    rng = np.random.default_rng(0)
    draws = np.stack([rng.normal(0, 1, (200, 1)), rng.normal(5, 1, (200, 1))])
    rhat, ess = po.rhat_and_ess(draws)
    assert rhat[0] > 1.5
    chains = po.Chains(draws, np.zeros((2, 200)), np.array([0, 3]), np.ones(2), np.ones(2),
                       np.ones(2), 10, 0.0, 0.0)
    post = po.Posterior(("basal.friction_deg",), {}, draws, chains, rhat, ess)
    notes = po.diagnose(post)
    assert any("not converged" in n and "basal.friction_deg" in n for n in notes)
    assert any("3 divergent" in n for n in notes)


def test_what_the_observations_pin_against_the_prior():
    """Draws on a ridge: ln a + ln b held to 4 +- 0.01, ln a - ln b spread over all the
    priors allow (log-uniform in [1, e^4] each). The narrow direction is pinned (far below
    PINNED_RATIO of the prior's sd along it), the ridge is left to the prior (wider along
    it than the independent priors: sqrt 2 of their sd), and the draws correlate
    negatively."""
    rng = np.random.default_rng(5)
    diff = rng.uniform(-4, 4, 4000)
    total = 4.0 + 0.01 * rng.standard_normal(4000)
    draws = np.exp(np.stack([(total + diff) / 2, (total - diff) / 2], axis=1))
    priors = {k: parse_distribution(k, "loguniform") for k in "ab"}
    lines = po.pinned_combinations(("a", "b"), draws, priors, {"a": (1, np.e**4),
                                                                "b": (1, np.e**4)})
    assert lines[0].startswith("The observations pin 1 of the 2")
    assert lines[1].startswith("Pinned: 0.71·ln(a) + 0.71·ln(b) (posterior sd 0.00")
    assert lines[2].startswith("Left to the prior: ")
    assert 1.3 < float(re.search(r"([\d.]+) of the prior's", lines[2]).group(1)) < 1.55
    assert [po.pinned_word(r) for r in (0.2, 0.6, 0.95)] == ["Pinned", "Narrowed",
                                                            "Left to the prior"]
    assert po.posterior_correlation(draws)[0, 1] < -0.5  # in user units: curved, not -1
    with pytest.raises(ValueError, match="hardly any of its mass"):
        po.prior_draws({"a": parse_distribution("a", "normal(100, 1)")}, {"a": (0, 1)}, 10)


@pytest.mark.parametrize("text, message", [
    ("normal(20)", "takes 2 arguments"),
    ("normal(20, -1)", "sd must be > 0"),
    ("lognormal(0, 1)", "median must be > 0"),
    ("uniform(5, 1)", "lower bound must be below"),
    ("gamma(2, 1)", "expected one of"),
    ("normal(a, 1)", "must be numbers"),
    ("normal(nan, 1)", "must be finite"),
])
def test_bad_priors_are_refused_naming_the_key(text, message):
    with pytest.raises(ValueError, match=message) as err:
        po.parse_priors([f"basal.friction_deg={text}"], ("basal.friction_deg",))
    assert "basal.friction_deg" in str(err.value)


def test_priors_on_keys_that_are_not_free_are_refused():
    with pytest.raises(ValueError, match="basal.turbulence_ms2: not a free key"):
        po.parse_priors(["basal.turbulence_ms2=normal(1,1)"], ("basal.friction_deg",))
    with pytest.raises(ValueError, match="expected KEY=DIST"):
        po.parse_priors(["basal.friction_deg"], ("basal.friction_deg",))
    with pytest.raises(ValueError, match="given twice"):
        po.parse_priors(["basal.friction_deg=uniform"] * 2, ("basal.friction_deg",))


def test_prior_densities():
    """Each prior's log density, up to a constant, against its formula."""
    p = jnp.array([2.0, 3.0])
    d = lambda text: np.asarray(parse_distribution("k", text).log_density(p))
    np.testing.assert_allclose(np.diff(d("uniform")), 0.0)
    np.testing.assert_allclose(np.diff(d("loguniform")), -np.log(1.5))
    np.testing.assert_allclose(np.diff(d("normal(2, 0.5)")), -0.5 * 4.0)
    want = lambda x: -np.log(x) - 0.5 * (np.log(x / 2.5) / 0.3) ** 2
    np.testing.assert_allclose(np.diff(d("lognormal(2.5, 0.3)")), want(3.0) - want(2.0))
    assert parse_distribution("k", "uniform(1, 4)").bounds == (1.0, 4.0)


def test_scene_priors_are_checked_and_round_trip(tmp_path):
    """[priors] in a scene: dotted keys (TOML's nested form) checked like --prior, named
    in the error, and kept by dumps/load."""
    from pathlib import Path

    from jaxflow import scene as sc

    twin = Path(__file__).parent / "data" / "twin_small.toml"
    text = twin.read_text() + '\n[priors]\nbasal.friction_deg = "normal(20, 3)"\n'
    (tmp_path / "s.toml").write_text(text)
    s = sc.load(tmp_path / "s.toml")
    assert s.data["priors"] == {"basal.friction_deg": "normal(20, 3)"}
    (tmp_path / "d.toml").write_text(sc.dumps(s))
    assert sc.load(tmp_path / "d.toml").data["priors"] == s.data["priors"]
    for bad, message in (('basal.friction_deg = "normal(20, -3)"', "sd must be > 0"),
                         ('basal.nope = "uniform"', "priors.basal.nope: not a scene key"),
                         ("basal.friction_deg = 3.0", "expected a string")):
        (tmp_path / "b.toml").write_text(twin.read_text() + f"\n[priors]\n{bad}\n")
        with pytest.raises(sc.SceneError, match=message):
            sc.load(tmp_path / "b.toml")


def test_delayed_acceptance_samples_the_exact_posterior_through_a_wrong_surrogate():
    """NUTS on a surrogate that is wrong on purpose (its mean shifted by ~0.4 sd, its
    precision 0.6 of the truth's), every move accepted again by the exact log-density
    (Christen & Fox 2005): the draws are the exact correlated Gaussian's, mean within 4
    Monte Carlo standard errors and covariance within 15 %, and the second stage rejects a
    share of the surrogate's moves."""
    cov = np.array([[1.0, 0.8, 0.0], [0.8, 1.0, 0.3], [0.0, 0.3, 0.5]])
    mean = np.array([1.0, -2.0, 0.5])
    prec = np.linalg.inv(cov)

    def exact(zs):
        d = zs - mean
        return -0.5 * np.einsum("ki,ij,kj->k", d, prec, d)

    wrong_prec, wrong_mean = jnp.asarray(0.6 * prec), jnp.asarray(mean + [0.4, -0.3, 0.2])
    ch = po.delayed_acceptance(lambda z: -0.5 * (z - wrong_mean) @ wrong_prec @ (z - wrong_mean),
                               exact, mean + np.random.default_rng(3).normal(size=(4, 3)),
                               warmup=200, draws=2000, seed=1)
    rhat, ess = po.rhat_and_ess(ch.positions)
    assert np.all(rhat < 1.02) and np.all(ess > 500)
    assert np.all((ch.exact_acceptance > 0.1) & (ch.exact_acceptance < 0.9))
    x = ch.positions.reshape(-1, 3)
    assert np.all(np.abs(x.mean(axis=0) - mean) < 4 * np.sqrt(np.diag(cov) / ess))
    np.testing.assert_allclose(np.cov(x.T), cov, atol=0.15)
    np.testing.assert_allclose(ch.logdensity, exact(ch.positions.reshape(-1, 3)).reshape(
        ch.logdensity.shape), rtol=1e-12)  # the chains carry the exact log-density


def test_surrogate_reproduces_values_and_gradients_and_padding_changes_nothing():
    """The gradient-enhanced Gaussian process (calibrate/surrogate.py) of two smooth,
    nonlinear residuals of three parameters from 25 points: it reproduces the values and
    the Jacobians it was given (to its nuggets), predicts between them to 5 % of the
    residuals' range, also with one point's Jacobian a million times too large (left out),
    and the padded arrays the sampler compiles against predict the same."""
    import jax

    from calibrate.surrogate import fit_surrogate, predict, whitening

    def f(z):
        return jnp.stack([jnp.sin(z[0]) + 0.3 * z[1] ** 2, jnp.exp(0.3 * z[2]) * z[0]])

    rng = np.random.default_rng(0)
    z = rng.normal(size=(25, 3))
    r, jac = np.asarray(jax.vmap(f)(jnp.asarray(z))), np.asarray(jax.vmap(jax.jacfwd(f))(
        jnp.asarray(z)))
    at_points = jax.jit(jax.vmap(predict, in_axes=(None, 0)))  # one program for every fit
    slopes = jax.jit(jax.vmap(jax.jacfwd(predict, argnums=1), in_axes=(None, 0)))
    sur = fit_surrogate(z, r, jac, np.zeros(3), whitening(np.eye(3)))
    arrays = sur.arrays(64)
    np.testing.assert_allclose(at_points(arrays, z), r, atol=0.01 * np.ptp(r))
    np.testing.assert_allclose(slopes(arrays, z), jac, atol=0.05 * np.abs(jac).max())
    test = 0.7 * rng.normal(size=(100, 3))
    truth = np.asarray(jax.vmap(f)(jnp.asarray(test)))
    pred = np.asarray(at_points(arrays, test))
    assert np.abs(pred - truth).max() < 0.05 * np.ptp(truth)
    wild = jac.copy()
    wild[3] *= 1e6  # autodiff through an event: a slope that says nothing; it is left out
    pred_wild = at_points(fit_surrogate(z, r, wild, np.zeros(3), whitening(np.eye(3)))
                          .arrays(64), test)
    assert np.abs(pred_wild - truth).max() < 0.05 * np.ptp(truth)
    unpadded = np.stack([np.asarray(sur(jnp.asarray(q))) for q in test[:5]])
    np.testing.assert_allclose(unpadded, pred[:5], rtol=1e-12, atol=1e-12)
