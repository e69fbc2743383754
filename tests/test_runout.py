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


# --- conservation with the rolling law --------------------------------------------------------------

BED = jf.Bed.from_units(d50_mm=50, particle_density_kgm3=2600, alpha0_mean_deg=23,
                        alpha0_sd_rad=0.1)


def _valley_profile():
    xs, zs = [0.0], [300.0]
    for dx, deg in ((100, 40), (150, 32), (200, 25), (200, 12), (200, 4)):
        xs.append(xs[-1] + dx)
        zs.append(zs[-1] - dx * math.tan(deg * DEG))
    return xs, zs


def test_mass_balance_and_bed_limits_with_exhausted_layer():
    xs, zs = _valley_profile()
    layer = 0.3  # thin: the flow exhausts it
    path = jf.Path.from_profile(xs, zs, cell_size_m=2.0, erodible_zones=[(80, 600, layer)],
                                width_m=8.0)
    s0 = jf.uniform_source(path, 10.0, 50.0, 400.0, 12)
    p = jf.RunoutParams.from_units(basal_friction_deg=22, turbulence_ms2=300,
                                   internal_friction_deg=35, unit_weight_knm3=20,
                                   bulking_ratio=1.2, law=jf.RollingLaw(BED))
    cfg = jf.RunoutConfig(t_end_s=120.0, save_every=100, n_saves=240)
    r = jf.simulate(path, s0, p, cfg)
    assert float(r.entrained_volume_m3) > 100.0
    assert abs(float(r.mass_balance_error(1.2))) < 1e-9
    removed_from_bed = float(jnp.sum((path.z0 - r.final.z_bed) * path.dx * path.width_m))
    assert removed_from_bed == pytest.approx(float(r.final.eroded_m3), rel=1e-9)
    z = np.asarray(r.z_bed)
    assert np.all(np.diff(z, axis=0) <= 1e-12)  # the bed never rises
    assert np.all(z >= np.asarray(path.z_rigid)[None, :] - 1e-12)  # nor sinks below rigid
    assert float(r.max_erosion_depth_m) == pytest.approx(layer, rel=1e-9)  # exhausted
    assert bool(r.stopped)
    assert _finite(r)


# --- hard cases: no NaN, physical behaviour ------------------------------------------------------

def _finite(tree):
    """No NaN or inf in the outputs of a run (or in any leaf of a Jacobian). The state's
    sentinels (min_dt, quiet_since start at inf) are not outputs."""
    if isinstance(tree, jf.RunoutResult):
        tree = (tree.t, tree.x, tree.u, tree.volume, tree.height, tree.rate, tree.z_bed,
                _outputs(tree), tree.max_entrainment_rate_mps, tree.max_flow_height_m,
                tree.duration_s)
    return all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(tree)
               if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating))


def _outputs(result):
    return jnp.stack([result.runout_distance_m, result.final_volume_m3,
                      result.max_front_velocity_mps])


def _check_grad_finite(path, s0, base, cfg):
    def f(phi, xi):
        p = eqx.tree_at(lambda q: (q.basal_friction_rad, q.turbulence_ms2), base, (phi, xi))
        return _outputs(jf.simulate(path, s0, p, cfg))
    jac = jax.jacfwd(f, argnums=(0, 1))(base.basal_friction_rad, base.turbulence_ms2)
    assert _finite(jac)


def test_mass_on_gentle_slope_does_not_move():
    """A thin sheet (0.3 m over 20 m) on 10 deg with 20 deg basal friction: the end slices'
    earth pressure (P/m = k g h / 2b ~ 0.25 m/s^2) is below the friction margin
    g (cos tan(phi_b) - sin) = 1.8 m/s^2, so nothing moves. (A thick block with vertical
    faces is not in equilibrium: its front face collapses, as it should.)"""
    path = incline(10 * DEG, 300.0)
    s0 = jf.uniform_source(path, 50.0, 70.0, 6.0, 8)
    base = params(20.0, phi_deg=35.0)
    cfg = jf.RunoutConfig(t_end_s=5.0, save_every=50, n_saves=20)
    r = jf.simulate(path, s0, base, cfg)
    assert bool(r.stopped) and float(r.runout_distance_m) == 0.0
    np.testing.assert_array_equal(np.asarray(r.final.x), np.asarray(s0.x))
    assert _finite(r)
    _check_grad_finite(path, s0, base, cfg)


def test_v_shaped_valley_oscillates_and_settles():
    path = jf.Path.from_profile([0, 200, 400], [100, 0, 100], cell_size_m=1.0)
    s0 = jf.uniform_source(path, 20.0, 40.0, 60.0, 6)
    base = params(4.0, xi=2000.0)
    cfg = jf.RunoutConfig(t_end_s=400.0, save_every=100, n_saves=800)
    r = jf.simulate(path, s0, base, cfg)
    assert _finite(r)
    v = np.asarray(r.u[:, -1])
    assert np.sum(np.diff(np.sign(v[np.abs(v) > 0.05])) != 0) >= 2  # back and forth
    assert bool(r.stopped)
    centre = float(jnp.mean(r.final.x))
    assert abs(centre - 200.0) < 60.0  # settled near the bottom of the V


def test_cliff_onto_flat_ground():
    path = jf.Path.from_profile([0, 50, 50 + 300 / math.tan(60 * DEG), 2000],
                                [300, 300, 0, 0], cell_size_m=2.0)
    s0 = jf.uniform_source(path, 10.0, 49.0, 2000.0, 10)
    base = params(25.0, xi=500.0)
    cfg = jf.RunoutConfig(t_end_s=200.0, save_every=200, n_saves=200)
    r = jf.simulate(path, s0, base, cfg)
    assert _finite(r) and bool(r.stopped)
    assert float(r.runout_distance_m) > 200.0
    _check_grad_finite(path, s0, base, jf.RunoutConfig(t_end_s=20.0, save_every=100, n_saves=40))


def test_thinning_slice_and_end_of_profile():
    """A frictionless-ish spreading mass: the front slice thins towards zero and runs past
    the end of the profile, onto the documented flat continuation."""
    path = incline(20 * DEG, 300.0)
    s0 = jf.depth_source(path, np.linspace(10, 40, 9), np.array([2, 2, 2, 2, 2, 2, 2, 1e-4]))
    base = params(1.0, xi=2000.0)
    cfg = jf.RunoutConfig(t_end_s=40.0, save_every=100, n_saves=80)
    r = jf.simulate(path, s0, base, cfg)
    assert _finite(r)
    assert bool(r.reached_end)
    assert float(jnp.min(r.height)) > 0.0
    _check_grad_finite(path, s0, base, jf.RunoutConfig(t_end_s=10.0, save_every=100, n_saves=20))


def test_dt_at_the_stability_limit():
    path = incline(30 * DEG, 600.0)
    s0 = jf.uniform_source(path, 10.0, 40.0, 300.0, 10)
    base = params(20.0)
    cfg = jf.RunoutConfig(cfl=1.0, dt_max_s=1.0, t_end_s=30.0, save_every=100, n_saves=30)
    r = jf.simulate(path, s0, base, cfg)
    assert _finite(r)
    assert float(r.final.min_dt) < 1.0  # the criterion, not dt_max, set the step
    assert np.all(np.diff(np.asarray(r.x), axis=1) > 0)  # slices stay ordered


# --- gradients ------------------------------------------------------------------------------------

SMOOTH_PATH = jf.Path.from_profile([0, 400], [400 * math.tan(32 * DEG), 0], cell_size_m=2.0,
                                   erodible_zones=[(0, 400, 5.0)], width_m=5.0)
SMOOTH_S0 = jf.uniform_source(SMOOTH_PATH, 10.0, 60.0, 400.0, 6)
SMOOTH_CFG = jf.RunoutConfig(t_end_s=8.0, save_every=100, n_saves=16)


def _smooth_outputs(theta):
    phi, xi, mean = theta
    law = jf.RollingLaw(eqx.tree_at(lambda b: b.alpha0.mean_rad, BED, mean))
    p = jf.RunoutParams(phi, xi, jnp.asarray(35 * DEG), jnp.asarray(2000.0), jnp.asarray(1.2), law)
    return _outputs(jf.simulate(SMOOTH_PATH, SMOOTH_S0, p, SMOOTH_CFG))


def test_gradients_match_finite_differences_forward_and_reverse():
    theta = jnp.array([20 * DEG, 300.0, 23 * DEG])
    out = _smooth_outputs(theta)
    assert float(out[1]) > 450.0  # entrainment is active
    jac_fwd = jax.jacfwd(_smooth_outputs)(theta)
    jac_rev = jax.jacrev(_smooth_outputs)(theta)
    np.testing.assert_allclose(jac_fwd, jac_rev, rtol=1e-9, atol=1e-12)
    f = jax.jit(_smooth_outputs)
    for j in range(3):
        h = 1e-4 * float(jnp.abs(theta[j]))
        e = jnp.zeros(3).at[j].set(h)
        fd = (f(theta + e) - f(theta - e)) / (2 * h)
        np.testing.assert_allclose(jac_fwd[:, j], fd, rtol=1e-3, atol=1e-9)
