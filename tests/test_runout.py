"""The slice runout against BENCHMARKS.md B1-B6, conservation, stability and gradients."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflow as jf
from jaxflow._runout import deformation_work, energy_form_power

G = 9.81
DEG = math.pi / 180


def params(friction_deg, *, xi=500.0, phi_deg=30.0, rho=2000.0, bulking=1.0, law=None):
    return jf.RunoutParams(jnp.asarray(friction_deg * DEG), jnp.asarray(xi),
                           jnp.asarray(phi_deg * DEG), jnp.asarray(rho), jnp.asarray(bulking),
                           law)


def incline(theta, length_m, cell=1.0, **kw):
    return jf.Path.from_profile([0, length_m * math.cos(theta)], [length_m * math.sin(theta), 0],
                                cell_size_m=cell, **kw)


def series_at(result, t):
    i = int(np.argmin(np.abs(np.asarray(result.t) - t)))
    assert abs(float(result.t[i]) - t) < 1e-9
    return i


# --- B1 Coulomb block and the energy line --------------------------------------------

@pytest.mark.parametrize("dt_max", [None, 0.001])
def test_b1_energy_line(dt_max):
    h_slope, theta, mu = 100.0, 30 * DEG, 0.4
    toe = h_slope / math.tan(theta)
    path = jf.Path.from_profile([0, toe, toe + 300], [h_slope, 0, 0], cell_size_m=0.05)
    ell = 0.5
    s0 = jf.initial_state(path, jnp.array([0.0, ell * math.cos(theta)]), jnp.array([ell]))
    steps = 30 if dt_max is None else 300  # enough steps for 30 s at dt_max
    cfg = jf.RunoutConfig(rheology="coulomb", curvature=False, t_end_s=30.0, save_every=200,
                          n_saves=steps, **({} if dt_max is None else {"dt_max_s": dt_max}))
    r = jf.simulate(path, s0, params(math.degrees(math.atan(mu))), cfg)
    # The block's centre starts ell/2 down the slope: its drop is H - (ell/2) sin(theta).
    drop = h_slope - ell / 2 * math.sin(theta)
    err_travel = float(r.runout_distance_m) / (drop / mu) - 1
    v_toe = math.sqrt(2 * G * drop * (1 - mu / math.tan(theta)))
    err_speed = float(r.max_front_velocity_mps) / v_toe - 1
    assert bool(r.stopped)
    assert abs(err_travel) < 1e-3 and abs(err_speed) < 1e-3
    if dt_max is not None:  # errors shrink with dt (first order)
        r0 = jf.simulate(path, s0, params(math.degrees(math.atan(mu))),
                         jf.RunoutConfig(rheology="coulomb", curvature=False, t_end_s=30.0,
                                         save_every=200, n_saves=30))
        assert abs(err_travel) < abs(float(r0.runout_distance_m) / (drop / mu) - 1)


# --- B2 Voellmy block ---------------------------------------------------------------------

B2_V = {1: 3.172668, 5: 12.830664, 10: 17.064785, 20: 18.047472}


@pytest.mark.parametrize("dt_max", [0.005, 0.001])
def test_b2_voellmy_slope(dt_max):
    theta, mu, xi, h = 30 * DEG, 0.2, 500.0, 2.0
    path = incline(theta, 1000.0)
    s0 = jf.initial_state(path, jnp.array([1.0, 1.0 + math.cos(theta)]), jnp.array([h]))
    cfg = jf.RunoutConfig(curvature=False, dt_max_s=dt_max, t_end_s=20.0,
                          save_every=int(round(0.5 / dt_max)), n_saves=40)
    r = jf.simulate(path, s0, params(math.degrees(math.atan(mu)), xi=xi), cfg)
    errs = [float(r.u[series_at(r, t), 0]) / v - 1 for t, v in B2_V.items()]
    assert max(map(abs, errs)) < (1e-3 if dt_max == 0.005 else 2e-4)


def test_b2_voellmy_flat_deceleration():
    mu, xi, h = 0.2, 500.0, 2.0
    path = jf.Path.from_profile([0, 500], [0, 0], cell_size_m=1.0)
    s0 = jf.initial_state(path, jnp.array([1.0, 2.0]), jnp.array([h]), 20.0)
    errs = []
    for dt_max in (0.005, 0.001):
        cfg = jf.RunoutConfig(curvature=False, dt_max_s=dt_max, t_end_s=10.0, save_every=100,
                              n_saves=int(round(10 / dt_max / 100)))
        r = jf.simulate(path, s0, params(math.degrees(math.atan(mu)), xi=xi), cfg)
        assert bool(r.stopped)
        errs.append((float(r.runout_distance_m) / 55.994510 - 1,
                     float(r.duration_s) / 6.885941 - 1))
    assert max(map(abs, errs[0])) < 1e-3
    assert abs(errs[1][0]) < abs(errs[0][0])


# --- B6 mass gain at rest (momentum conserved) ------------------------------------------------

def test_b6_mass_gain_at_rest():
    theta, mu, rho, q, m0 = 30 * DEG, 0.3, 2000.0, 50.0, 1000.0
    # A large bulking ratio makes the bed's own lowering negligible (the slice would
    # otherwise sit in its own scour, which the rigid-block solution ignores).
    bulking = 1000.0
    path = incline(theta, 2000.0, erodible_zones=[(0, 2000, 5.0)])
    s0 = jf.initial_state(path, jnp.array([1.0, 1.0 + math.cos(theta)]), jnp.array([m0 / rho]))
    law = jf.ConstantRate(jnp.asarray(q / (rho * bulking)))
    a = G * (math.sin(theta) - mu * math.cos(theta))
    worst = []
    for dt_max in (0.005, 0.001):  # the default, then finer (Dt_e = 10 dt follows)
        cfg = jf.RunoutConfig(rheology="coulomb", curvature=False, energy_form=False,
                              dt_max_s=dt_max, t_end_s=20.0, save_every=int(round(0.5 / dt_max)),
                              n_saves=40)
        r = jf.simulate(path, s0, params(math.degrees(math.atan(mu)), rho=rho, bulking=bulking,
                                         law=law), cfg)
        errs = []
        for t, v in {5: 10.603293, 10: 19.635727, 20: 35.344309}.items():
            i = series_at(r, t)
            errs.append(abs(float(r.u[i, 0]) / v - 1))
            assert float(r.u[i, 0]) < a * t  # slower than without gain
            # the mass misses only the first entrainment step (the slice starts at rest)
            assert float(rho * r.volume[i, 0]) == pytest.approx(m0 + q * t, abs=1.01 * q * 10 * dt_max)
        assert abs(float(r.mass_balance_error(bulking))) < 1e-12
        worst.append(max(errs))
    assert worst[0] < 1e-3 and worst[1] < worst[0]


# --- B3 dam break and B4 parabolic cap -------------------------------------------------------------

def _l1(result, t, theta, s_origin, exact, lo, hi):
    i = series_at(result, t)
    x = np.asarray(result.x[i])
    sc = (x[1:] + x[:-1]) / 2 / math.cos(theta) - s_origin
    grid = np.linspace(lo, hi, 4000)
    hn = np.interp(grid, sc, np.asarray(result.height[i]), left=0, right=0)
    he = exact(grid)
    return np.trapezoid(np.abs(hn - he), grid) / np.trapezoid(he, grid)


HYDRO = jf.RunoutConfig(rheology="coulomb", earth_pressure="isotropic", curvature=False,
                        energy_form=False, t_end_s=10.0, save_every=100, n_saves=20)


def test_b3_dam_break():
    theta, delta, h0 = 22 * DEG, 21 * DEG, 1.0
    m = G * (math.sin(theta) - math.cos(theta) * math.tan(delta))
    c0 = math.sqrt(G * h0 * math.cos(theta))
    assert m == pytest.approx(0.183389, abs=1e-6) and c0 == pytest.approx(3.015903, abs=1e-6)
    path = incline(theta, 400.0, cell=0.5)
    s_dam, reservoir = 100.0, 80.0  # long enough that the back's rarefaction stays behind x_A
    errs = {}
    for n in (100, 200):
        s_if = np.linspace(s_dam - reservoir, s_dam, n + 1)
        s0 = jf.depth_source(path, s_if * math.cos(theta), np.full(n, h0))
        r = jf.simulate(path, s0, params(21.0), HYDRO)
        for t in (5.0, 10.0):
            x_a, x_b = 0.5 * m * t * t - c0 * t, 0.5 * m * t * t + 2 * c0 * t

            def exact(x, t=t, x_a=x_a, x_b=x_b):
                fan = (2 * c0 - x / t + 0.5 * m * t) ** 2 / (9 * G * math.cos(theta))
                return np.where(x <= x_a, h0, np.where(x < x_b, fan, 0.0))

            errs[n, t] = _l1(r, t, theta, s_dam, exact, x_a, x_b)
    for t in (5.0, 10.0):
        assert errs[200, t] <= 0.05
        assert errs[200, t] < errs[100, t]


def test_b4_parabolic_cap():
    theta, delta, length0, vol = 35 * DEG, 25 * DEG, 80.0, 426.6667
    hc0 = 3 * vol / (4 * length0)
    ref = {5.0: (89.659087, 3.569075, 23.494897), 10.0: (115.157073, 2.778813, 93.979587)}
    path = incline(theta, 800.0, cell=0.5)
    s_c = 200.0
    errs = {}
    for n in (100, 200):
        xi = np.linspace(-1, 1, n + 1)
        cumulative = hc0 * length0 * (xi - xi**3 / 3)
        s0 = jf.initial_state(path, (s_c + length0 * xi) * math.cos(theta), np.diff(cumulative))
        r = jf.simulate(path, s0, params(25.0), HYDRO)
        for t, (length, hc, xc) in ref.items():
            assert hc == pytest.approx(3 * vol / (4 * length), rel=1e-5)
            errs[n, t] = _l1(r, t, theta, s_c, lambda x: hc * np.clip(1 - ((x - xc) / length) ** 2,
                                                                       0, None),
                             xc - length, xc + length)
    for t in ref:
        assert errs[200, t] <= 0.05
        assert errs[200, t] < errs[100, t]


# --- B5 earth-pressure coefficients --------------------------------------------------------------

def test_b5_coefficients():
    sh = lambda p, d: jf.earth_pressure_coefficients(jnp.asarray(p * DEG), jnp.asarray(d * DEG),  # noqa: E731
                                                     "savage_hutter")
    rk = lambda p: jf.earth_pressure_coefficients(jnp.asarray(p * DEG), kind="rankine")  # noqa: E731
    for (ka, kp), (ea, ep) in [(sh(35, 25), (0.705242, 3.255920)), (sh(30, 20), (0.631656, 2.701678)),
                               (rk(35), (0.270990, 3.690172)), (rk(30), (1 / 3, 3.0))]:
        assert float(ka) == pytest.approx(ea, abs=5e-7) and float(kp) == pytest.approx(ep, abs=5e-7)
    ka, kp = sh(30, 0)  # delta = 0: Savage-Hutter reduces to Rankine
    assert float(ka) == pytest.approx(1 / 3) and float(kp) == pytest.approx(3.0)


# --- the energy form ------------------------------------------------------------------------------

def test_energy_form_equals_momentum_form_for_uniform_strain():
    rng = np.random.default_rng(1)
    n = 6
    length = np.full(n, 2.0)
    u_if = 3.0 + 0.7 * np.arange(n + 1) * 2.0  # linear velocity field: uniform strain
    u = (u_if[1:] + u_if[:-1]) / 2
    h, rho, width, theta, k = 1.5, 2000.0, 3.0, 0.4, 1.7
    m = rho * h * length * width
    p = 0.5 * k * rho * G * math.cos(theta) * h**2 * width
    p_left = np.concatenate([[p], np.full(n - 1, p)])
    p_right = np.full(n, p)
    args = (p_left, p_right, u_if, u, m, rho, math.cos(theta), h, length, width, np.full(n, k))
    np.testing.assert_allclose(deformation_work(*args), 0.0, atol=1e-9 * p * u.max())
    power = energy_form_power(m, u, theta, h, p_left, p_right, u_if, rho, length, width,
                              np.full(n, k))
    momentum = u * (m * G * math.sin(theta) + p_left - p_right)
    np.testing.assert_allclose(power, momentum, rtol=1e-12)
    # A non-uniform field: the energy form differs from the momentum form by X exactly.
    u_if2 = u_if + rng.normal(0, 0.5, n + 1)
    u2 = (u_if2[1:] + u_if2[:-1]) / 2
    args2 = (p_left, p_right, u_if2, u2, m, rho, math.cos(theta), h, length, width, np.full(n, k))
    power2 = energy_form_power(m, u2, theta, h, p_left, p_right, u_if2, rho, length, width,
                               np.full(n, k))
    np.testing.assert_allclose(power2 - u2 * (m * G * math.sin(theta) + p_left - p_right),
                               deformation_work(*args2), rtol=1e-10, atol=1e-6)
