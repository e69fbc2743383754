"""The particle-scale kernel: thresholds, t(alpha0) on both paths, slip, the rate."""

import json
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflow as jf
from jaxflow.cli import main

DEG = math.pi / 180
FLUME = {"d50_mm": 4.0, "particle_density_kgm3": 2700.0, "alpha0_mean_deg": 25.0, "alpha0_sd_rad": 0.1}
FLUME_SLOPE = 31 * DEG
FLUME_TAU = 5040 * math.tan(39 * DEG)  # Coulomb stress at x = 32 m, §3.6 (docs/verification.md B7)


def bed(**kw):
    return jf.Bed.from_units(**{**FLUME, **kw})


# One compiled function per static configuration, shared by every test.
@eqx.filter_jit
def _times(grain, drag, theta, alpha0, method):
    kw = {"solver": diffrax.Dopri8(), "rtol": 1e-12, "atol": 1e-14} if method == "ode" else {}
    return jax.vmap(lambda t, th, a: jf.rolling_time(grain, t, th, a, method=method, **kw))(
        drag, theta, alpha0)


def times(grain, drag, theta, alpha0, method="quadrature"):
    return _times(grain, *_arrays((drag, theta, alpha0)), method)


@eqx.filter_jit
def _rate(b, tau, theta, method):
    return jf.rolling_rate_from_stress(b, tau, theta, method=method)


def rate(b, tau, theta, method="quadrature"):
    return _rate(b, jnp.asarray(tau, float), jnp.asarray(theta, float), method)


def rate_of(b, tau, theta, mean, sd):
    """The rate as a function of its four continuous inputs (all array leaves)."""
    dist = jf.Alpha0Distribution(mean, sd, b.alpha0.kind)
    return jf.rolling_rate_from_stress(jf.Bed(b.grain, dist), tau, theta)


_rate_and_grad = eqx.filter_jit(jax.value_and_grad(rate_of, argnums=(1, 2, 3, 4)))
_rate_jit = eqx.filter_jit(rate_of)


def _arrays(args):  # Python floats would be static under filter_jit: one compile each
    return [jnp.asarray(a, dtype=float) for a in args]


def rate_and_grad(b, *args):
    return _rate_and_grad(b, *_arrays(args))


def rate_jit(b, *args):
    return _rate_jit(b, *_arrays(args))


# --- thresholds (B7, eq. [3-1], [3-2], [A-17]) -----------------------------------------

def test_rolling_threshold_b7():
    g = bed().grain
    assert float(jf.rolling_threshold(g, FLUME_SLOPE, 1 * DEG)) == pytest.approx(16.17, abs=0.005)
    assert float(jf.drag_from_stress(FLUME_TAU, g.radius_m)) == pytest.approx(16.33, abs=0.005)


def test_alpha0_min_inverts_threshold():
    g = bed().grain
    for theta in (0.0, 0.3, 1.0):
        for a0 in (0.01, 0.3, 0.9):
            t = jf.rolling_threshold(g, theta, a0)
            if a0 < math.pi / 2 - theta:
                assert float(jf.alpha0_min(g, t, theta)) == pytest.approx(a0, rel=1e-12)
    assert float(jf.alpha0_min(g, 0.0, 0.3)) == pytest.approx(math.pi / 2 - 0.3)


def test_shear_threshold_and_modes():
    g = bed().grain
    t_s = float(jf.shear_threshold(g, 0.0, 0.0, 2000.0, 35 * DEG))
    # Flat bed, no flow: (rho_b g 2R) tan(phi) 2R.
    assert t_s == pytest.approx(2700 * 9.81 * 0.004 * math.tan(35 * DEG) * 0.004, rel=1e-12)
    assert [jf.MODES[int(jf.erosion_mode(t, 1.0, 2.0))] for t in (0.5, 1.5, 3.0)] == [
        "none", "rolling", "rolling_and_shear"]
    assert jf.MODES[int(jf.erosion_mode(1.5, 2.0, 1.0))] == "shear"
    assert jf.MODES[int(jf.erosion_mode(1.5, 1.0, None))] == "rolling"


def test_slip_onset_is_where_mu_min_equals_mu():
    g = bed(contact_friction=0.7).grain
    drag = 16.3
    a_s = jf.slip_onset_angle(g, drag, FLUME_SLOPE)
    assert float(jf.minimum_contact_friction(g, drag, FLUME_SLOPE, a_s)) == pytest.approx(0.7)
    alphas = jnp.linspace(0.02, math.pi / 2 - FLUME_SLOPE, 50)
    mu_min = jf.minimum_contact_friction(g, drag, FLUME_SLOPE, alphas)
    assert np.all(np.diff(np.asarray(mu_min)) > 0)  # monotone: at most one switch


# --- t(alpha0): the two paths ----------------------------------------------------------

def _grid():
    g_roll = bed().grain
    pts = []
    for theta in (0.0, 15 * DEG, 31 * DEG, 60 * DEG):
        for a0_frac in (0.02, 0.3, 0.7, 0.98):
            a0 = a0_frac * (math.pi / 2 - theta)
            t_r = float(jf.rolling_threshold(g_roll, theta, a0))
            for factor in (1.5, 10.0, 1e3):
                pts.append((t_r * factor, theta, a0))
    return np.array(pts).T


@pytest.mark.parametrize("friction", [None, 0.7, 0.2])
def test_ode_matches_quadrature(friction):
    g = bed(contact_friction=friction).grain
    drag, theta, a0 = _grid()
    tq = times(g, drag, theta, a0)
    to = times(g, drag, theta, a0, method="ode")
    assert np.all(np.isfinite(tq))
    np.testing.assert_allclose(to, tq, rtol=1e-8)


def test_threshold_behaviour():
    """At T = T_R(alpha0) the grain is in equilibrium: t = inf. Just above, t diverges like
    log(1 / (T - T_R)); both paths agree there too (looser, as the ODE's event is slow)."""
    g = bed().grain
    a0 = 10 * DEG
    t_r = float(jf.rolling_threshold(g, FLUME_SLOPE, a0))
    eps = np.array([1e-2, 1e-4, 1e-6, 1e-8])
    n = len(eps)
    tq = np.asarray(times(g, t_r * (1 + eps), np.full(n, FLUME_SLOPE), np.full(n, a0)))
    to = np.asarray(times(g, t_r * (1 + eps), np.full(n, FLUME_SLOPE), np.full(n, a0), "ode"))
    np.testing.assert_allclose(to, tq, rtol=1e-6)
    steps = np.diff(tq)  # equal steps per decade of eps: logarithmic divergence
    np.testing.assert_allclose(steps, steps[-1], rtol=0.02)
    at = times(g, np.array([t_r, t_r * (1 - 1e-12), 0.0]), np.full(3, FLUME_SLOPE),
               np.full(3, a0))
    assert np.all(np.isinf(np.asarray(at)))


def test_time_gradient_finite_across_threshold():
    g = bed().grain
    a0 = 10 * DEG
    t_r = float(jf.rolling_threshold(g, FLUME_SLOPE, a0))
    grad = jax.jit(jax.grad(lambda t: jnp.where(
        jnp.isfinite(jf.rolling_time(g, t, FLUME_SLOPE, a0)),
        jf.rolling_time(g, t, FLUME_SLOPE, a0), 0.0)))
    for t in (t_r * (1 - 1e-9), t_r, t_r * (1 + 1e-9), t_r * 2):
        assert np.isfinite(float(grad(t)))


def test_large_contact_friction_gives_pure_rolling():
    drag, theta, a0 = _grid()
    t_roll = times(bed().grain, drag, theta, a0)
    t_big = times(bed(contact_friction=1e9).grain, drag, theta, a0)
    np.testing.assert_allclose(t_big, t_roll, rtol=1e-12)
    t_slip = times(bed(contact_friction=0.3).grain, drag, theta, a0)
    assert np.all(np.asarray(t_slip) <= np.asarray(t_roll) * (1 + 1e-12))  # slip frees the grain


def test_slip_trajectory_matches_first_integral():
    """The piecewise ODE of rolling_trajectory (state-dependent switch) reaches the top at
    the phase-wise first-integral time."""
    g = bed(contact_friction=0.7).grain
    drag, a0 = 16.3, 10 * DEG
    t_top = float(jf.rolling_time(g, drag, FLUME_SLOPE, a0))
    ts = jnp.linspace(0.0, t_top, 201)
    traj = jf.rolling_trajectory(g, drag, FLUME_SLOPE, a0, ts, rtol=1e-11, atol=1e-13)
    assert float(traj["alpha"][-1]) == pytest.approx(math.pi / 2 - FLUME_SLOPE, abs=1e-6)
    slip = np.asarray(traj["slipping"])
    assert slip[-1] and not slip[0] and np.all(np.diff(slip.astype(int)) >= 0)
    # While slipping the spin lags the pivot rate (the contact slides forward).
    assert np.all(np.asarray(traj["spin"])[slip][1:] < np.asarray(traj["alpha_dot"])[slip][1:])


# --- the rate ----------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["quadrature", "ode"])
def test_flume_rate_b7(method):
    r = float(rate(bed(), FLUME_TAU, FLUME_SLOPE, method))
    assert r == pytest.approx(0.0038, rel=0.03)


def test_grain_radius_d50_doubles_the_threshold_stress_and_the_flume_rate():
    """R = d50 (the thesis's Ch. 6 and 7) against R = d50 / 2 (Ch. 3, App. A): the rolling
    threshold as a stress, T_R / (2R), doubles (T_R ~ R^2 over an area ~ R), and the
    flume's rate goes from 0.0038 to ~0.0076 m/s."""
    half, full = bed(), bed(grain_radius="d50")
    assert float(full.grain.radius_m) == pytest.approx(2 * float(half.grain.radius_m), rel=1e-15)
    stress = lambda b: float(jf.stress_from_drag(
        jf.rolling_threshold(b.grain, FLUME_SLOPE, 25 * DEG), b.grain.radius_m))
    assert stress(full) == pytest.approx(2 * stress(half), rel=1e-12)
    assert float(rate(full, FLUME_TAU, FLUME_SLOPE)) == pytest.approx(0.0076, rel=0.01)


def test_flume_rate_cli(capsys):
    argv = ["rate", "--d50-mm", "4", "--particle-density", "2700", "--slope-deg", "31",
            "--shear-stress-pa", str(FLUME_TAU), "--alpha0-mean-deg", "25",
            "--alpha0-sd-rad", "0.1", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rate_mps"] == pytest.approx(0.0038, rel=0.03)
    assert out["drag_force_n"] == pytest.approx(16.33, abs=0.005)
    assert out["alpha0_min_deg"] == pytest.approx(0.991, abs=1e-3)
    assert out["mode"] == "rolling" and out["method"] == "quadrature"
    assert main(argv[:-1] + ["--method", "ode", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rate_mps"] == pytest.approx(out["rate_mps"],
                                                                             rel=1e-6)
    assert main(argv + ["--grain-radius", "d50"]) == 0
    d50 = json.loads(capsys.readouterr().out)
    assert d50["grain_radius"] == "d50" and d50["rate_mps"] == pytest.approx(0.0076, rel=0.01)


def test_rate_quadrature_converges():
    b = bed()
    ref = float(jf.rolling_rate_from_stress(b, FLUME_TAU, FLUME_SLOPE, n_alpha=256))
    assert float(rate(b, FLUME_TAU, FLUME_SLOPE)) == pytest.approx(ref, rel=1e-5)
    bs = bed(contact_friction=0.7)
    ref = float(jf.rolling_rate_from_stress(bs, FLUME_TAU, FLUME_SLOPE, n_alpha=256))
    assert float(rate(bs, FLUME_TAU, FLUME_SLOPE)) == pytest.approx(ref, rel=1e-5)


def test_uniform_pdf_rate_against_fine_sum():
    """The uniform-PDF rate against a brute-force midpoint sum over alpha0 (1e5 bins)."""
    b = bed(pdf="uniform")
    r = float(rate(b, FLUME_TAU, FLUME_SLOPE))
    top = math.pi / 2 - FLUME_SLOPE
    a_min = float(jf.alpha0_min(b.grain, jf.drag_from_stress(FLUME_TAU, b.grain.radius_m),
                                FLUME_SLOPE))
    edges = np.linspace(a_min, top, 100_001)
    mids = (edges[1:] + edges[:-1]) / 2
    drag = float(jf.drag_from_stress(FLUME_TAU, b.grain.radius_m))
    t = np.asarray(times(b.grain, np.full(mids.size, drag), np.full(mids.size, FLUME_SLOPE),
                         mids))
    brute = np.sum(2 * 0.002 * np.sin(mids) / t) * (edges[1] - edges[0]) / top
    assert r == pytest.approx(brute, rel=2e-3)  # midpoint error at the 1/sqrt end


def test_rate_monotone_in_drag_and_zero_without_drag():
    b = bed()
    taus = jnp.concatenate([jnp.array([-10.0, 0.0]), jnp.geomspace(1e-3, 1e6, 40)])
    r = np.asarray(jf.rolling_rate_batch(b, taus, jnp.full(taus.shape, FLUME_SLOPE)))
    assert r[0] == 0.0 and r[1] == 0.0  # T_R(pi/2 - theta) = 0 is the smallest threshold
    assert np.all(r[2:] > 0) and np.all(np.diff(r[1:]) >= 0)


def test_inertia_option_about_100x():
    thesis = float(rate(bed(), FLUME_TAU, FLUME_SLOPE))
    disk = float(rate(bed(inertia="disk"), FLUME_TAU, FLUME_SLOPE))
    assert 50 < disk / thesis < 200


def _fd(f, args, i, rel=1e-4):
    h = rel * max(abs(float(args[i])), 1e-4)
    up, dn = list(args), list(args)
    up[i] = up[i] + h
    dn[i] = dn[i] - h
    return (float(f(*up)) - float(f(*dn))) / (2 * h)


def _gradient_cases():
    g = bed().grain
    t_r_mean = float(jf.rolling_threshold(g, FLUME_SLOPE, 25 * DEG))
    cases = {
        "flume": (FLUME_TAU, FLUME_SLOPE, 25 * DEG, 0.1),
        "below_T_R(mean)": (jf.stress_from_drag(t_r_mean * (1 - 1e-6), 0.002), FLUME_SLOPE,
                            25 * DEG, 0.1),
        "at_T_R(mean)": (jf.stress_from_drag(t_r_mean, 0.002), FLUME_SLOPE, 25 * DEG, 0.1),
        "above_T_R(mean)": (jf.stress_from_drag(t_r_mean * (1 + 1e-6), 0.002), FLUME_SLOPE,
                            25 * DEG, 0.1),
        "mean_near_0": (FLUME_TAU, FLUME_SLOPE, 1e-4, 0.1),
        "mean_near_top": (FLUME_TAU, FLUME_SLOPE, (59 - 1e-4) * DEG, 0.1),
        "theta_0": (FLUME_TAU, 0.0, 25 * DEG, 0.1),
        "theta_60": (FLUME_TAU, 60 * DEG, 25 * DEG, 0.1),
        "drag_1e6_threshold": (jf.stress_from_drag(16.17e6, 0.002), FLUME_SLOPE, 25 * DEG, 0.1),
        "sd_tiny": (FLUME_TAU, FLUME_SLOPE, 25 * DEG, 1e-6),
        "sd_large": (FLUME_TAU, FLUME_SLOPE, 25 * DEG, 10.0),
    }
    return cases


# One worker runs the gradient checks (pytest-xdist's loadgroup): each gradient program is
# compiled once, not by both workers at the same time.
@pytest.mark.xdist_group("rate_gradient")
@pytest.mark.parametrize("friction", [None, 0.7])
@pytest.mark.parametrize("case", list(_gradient_cases()))
def test_rate_gradients_match_finite_differences(case, friction):
    b = bed(contact_friction=friction)
    args = tuple(float(a) for a in _gradient_cases()[case])
    value, grads = rate_and_grad(b, *args)
    assert np.isfinite(float(value)) and float(value) > 0
    for i, gi in enumerate(grads):
        gi = float(gi)
        assert np.isfinite(gi), (case, i)
        if case == "theta_0" and i == 1:
            continue  # theta = 0 is the edge of the domain: one-sided, checked below
        fd = _fd(lambda *a: rate_jit(b, *a), args, i)
        # Tolerance in elasticity terms: d ln E / d ln p agree to 1e-7 (a tiny sd has a
        # tiny, second-order gradient that is below the quadrature's noise otherwise).
        scale = 1e-7 * abs(float(value)) / max(abs(args[i]), 1e-12)
        assert gi == pytest.approx(fd, rel=2e-4, abs=scale), (case, i)


@pytest.mark.xdist_group("rate_gradient")
def test_rate_gradient_theta_zero_one_sided():
    b = bed()
    _, grads = rate_and_grad(b, FLUME_TAU, 0.0, 25 * DEG, 0.1)
    h = 1e-6
    fd = (float(rate_jit(b, FLUME_TAU, h, 25 * DEG, 0.1)) - float(rate_jit(b, FLUME_TAU, 0.0,
                                                                              25 * DEG, 0.1))) / h
    assert float(grads[1]) == pytest.approx(fd, rel=1e-3)


def test_batch_compiles_once():
    b = bed()
    traced = eqx.debug.assert_max_traces(jf.rolling_rate_batch.__wrapped__, max_traces=1)
    f = eqx.filter_jit(traced)
    for seed in range(3):
        taus = jnp.asarray(np.random.default_rng(seed).uniform(10, 5000, 30))
        thetas = jnp.asarray(np.random.default_rng(seed + 10).uniform(0, 0.9, 30))
        r = f(b, taus, thetas)
        assert r.shape == (30,) and np.all(np.isfinite(np.asarray(r)))
    # New material values are array leaves, not static: no recompile either.
    f(bed(d50_mm=50.0, alpha0_mean_deg=18.0), taus, thetas)


# --- distribution and helpers ---------------------------------------------------------------

@pytest.mark.parametrize("mean_deg,sd", [(25.0, 0.1), (0.0, 0.1), (59.0, 0.1), (30.0, 10.0),
                                         (50.0, 0.01)])
def test_truncated_normal(mean_deg, sd):
    d = jf.Alpha0Distribution(jnp.asarray(mean_deg * DEG), jnp.asarray(sd))
    theta = FLUME_SLOPE
    top = math.pi / 2 - theta
    x = np.linspace(0, top, 200_001)
    pdf = np.asarray(d.pdf(x, theta))
    assert np.trapezoid(pdf, x) == pytest.approx(1.0, rel=1e-6)
    q = jnp.linspace(0.001, 0.999, 17)
    np.testing.assert_allclose(d.cdf(d.icdf(q, theta), theta), q, atol=1e-10)
    cdf_num = np.concatenate([[0], np.cumsum((pdf[1:] + pdf[:-1]) / 2 * np.diff(x))])
    np.testing.assert_allclose(d.cdf(x[::5000], theta), cdf_num[::5000], atol=1e-6)


def test_pivot_and_friction_helpers():
    assert float(jf.li_komar_pivot_angle_deg(1.0)) == 32.0
    assert float(jf.li_komar_pivot_angle_deg(4.0)) == 16.0
    assert float(jf.alpha0_from_pivot_angle(32 * DEG, 10 * DEG)) == pytest.approx(48 * DEG)
    for phi in (10 * DEG, 25 * DEG, 35 * DEG):
        assert float(jf.caquot_contact_friction(jf.caquot_bulk_friction(phi))) == pytest.approx(phi)
        assert float(jf.bishop_contact_friction(jf.bishop_bulk_friction(phi))) == pytest.approx(phi)
    assert math.tan(float(jf.caquot_bulk_friction(0.3))) == pytest.approx(math.pi / 2 * math.tan(0.3))


# --- other laws ---------------------------------------------------------------------------------

def test_other_laws():
    flow = jf.FlowAtBed(
        shear_stress_pa=jnp.array([20000.0, 100.0]), slope_rad=jnp.array([0.3, 0.3]),
        height_m=jnp.array([1.0, 1.0]), speed_mps=jnp.array([5.0, 0.0]),
        density_kgm3=jnp.array([2000.0, 2000.0]))
    phi = 20 * DEG
    res = 2000 * 9.81 * 1.0 * math.cos(0.3) * math.tan(phi)
    dyn = jf.MedinaDynamic(jnp.asarray(phi)).rate(flow, 0.01)
    assert float(dyn[0]) == pytest.approx((20000 - res) / (2000 * 5.0))
    assert float(dyn[1]) == 0.0
    stat = jf.MedinaStatic(jnp.asarray(35 * DEG)).rate(flow, 0.01)
    res35 = 2000 * 9.81 * math.cos(0.3) * math.tan(35 * DEG)
    h_ent = (20000 - res35) / (2000 * 9.81 * (math.cos(0.3) * math.tan(35 * DEG) - math.sin(0.3)))
    assert h_ent > 0 and float(stat[0]) == pytest.approx(h_ent / 0.01)
    grow = jf.GrowthLaw(jnp.asarray(0.002)).rate(flow)
    assert float(grow[0]) == pytest.approx(0.002 * 1.0 * 5.0)
    e = float(jf.growth_rate_from_volumes(355.0, 20000.0, 500.0))
    assert e == pytest.approx(math.log(20000 / 355) / 500)
    roll = jf.RollingLaw(bed()).rate(flow)
    assert np.all(np.asarray(roll) > 0)
    for law in (jf.RollingLaw, jf.MedinaDynamic, jf.MedinaStatic, jf.GrowthLaw):
        assert set(law.needs) <= set(jf.FlowAtBed.__dataclass_fields__)


# --- bad input ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kw,name", [
    ({"d50_mm": 0.0}, "d50_mm"), ({"d50_mm": -1.0}, "d50_mm"),
    ({"particle_density_kgm3": 0.0}, "particle_density_kgm3"),
    ({"alpha0_sd_rad": 0.0}, "alpha0_sd_rad"), ({"alpha0_sd_rad": float("nan")}, "alpha0_sd_rad"),
    ({"alpha0_mean_deg": -1.0}, "alpha0_mean_deg"), ({"alpha0_mean_deg": 95.0}, "alpha0_mean_deg"),
    ({"d50_mm": float("nan")}, "d50_mm"), ({"pdf": "gamma"}, "pdf"),
])
def test_bad_bed_input(kw, name):
    with pytest.raises(ValueError, match=name):
        bed(**kw)


def test_bad_slope_and_mean_outside_support():
    b = bed()
    for bad in (-0.1, math.pi / 2, float("nan")):
        with pytest.raises(ValueError, match="slope_rad"):
            b.check_slope(bad)
    with pytest.raises(ValueError, match="alpha0_mean_deg"):
        bed(alpha0_mean_deg=70.0).check_slope(FLUME_SLOPE)


@pytest.mark.parametrize("flag,value", [("--d50-mm", "0"), ("--particle-density", "-1"),
                                        ("--alpha0-sd-rad", "0"), ("--slope-deg", "90"),
                                        ("--slope-deg", "nan"), ("--alpha0-mean-deg", "70")])
def test_cli_bad_input(flag, value, capsys):
    argv = {"--d50-mm": "4", "--particle-density": "2700", "--slope-deg": "31",
            "--shear-stress-pa": "4081", "--alpha0-mean-deg": "25", "--alpha0-sd-rad": "0.1"}
    argv[flag] = value
    code = main(["rate"] + [x for kv in argv.items() for x in kv])
    err = capsys.readouterr().err
    assert code == 2 and "error" in err and "Traceback" not in err
    assert flag in err or flag.strip("-").replace("-", "_") in err


# --- the per-run rate table (RateTable) ---------------------------------------------------
@eqx.filter_jit
def _table_rates(b, slope_max, tau, theta):
    return jf.RateTable.build(b, slope_max)(tau, theta)


def test_rate_table_matches_kernel():
    """Log Catmull-Rom interpolation of the tabulated rate against the kernel at random
    (tau, theta) at the defaults (16 nodes per decade x 24 slopes on [0, 55 deg]): within
    0.15 % where the rate exceeds 1e-4 of its maximum, 0.4 % down to 1e-6 (measured on 2000
    points: 1.3e-3 and 3.4e-3)."""
    rng = np.random.default_rng(1)
    b = bed(d50_mm=50.0, particle_density_kgm3=2600.0, alpha0_mean_deg=23.0)
    tau = np.exp(rng.uniform(np.log(50.0), np.log(2e5), 200))
    theta = np.deg2rad(rng.uniform(0.0, 50.0, 200))
    ref = np.asarray(jf.rolling_rate_batch(b, tau, theta))
    got = np.asarray(_table_rates(b, jnp.asarray(55 * DEG), jnp.asarray(tau), jnp.asarray(theta)))
    assert np.all(np.isfinite(got)) and np.all(got >= 0)
    for level, tol in ((1e-4, 1.5e-3), (1e-6, 4e-3)):
        m = ref > level * ref.max()
        assert np.max(np.abs(got[m] - ref[m]) / ref[m]) < tol
    # below the grid the rate falls linearly to zero; zero stress gives zero
    assert float(_table_rates(b, jnp.asarray(55 * DEG), jnp.asarray(0.0), jnp.asarray(0.3))) == 0


def test_rate_table_interpolation_jvp_is_the_formulas_derivative():
    """The table's interpolation has its own forward-mode rule (slopes contracted once with
    the nodes): it gives the derivative that autodiff of the formula gives, in the two
    coordinates and in the nodes, inside the grid and beyond it (held: zero), in forward and
    reverse mode, with three tangents at once as a Jacobian takes them."""
    from jaxflow._rate import _interpolate

    rng = np.random.default_rng(3)
    values = jnp.asarray(rng.normal(size=(12, 9)))  # 10 x 7 nodes and their ghosts
    f = jnp.asarray(np.r_[rng.uniform(0.01, 8.99, 20), -0.7, 9.4])
    g = jnp.asarray(np.r_[rng.uniform(0.01, 5.99, 20), 6.3, -0.2])
    plain = _interpolate.fun  # the formula itself, differentiated by autodiff
    tangents = [jnp.asarray(rng.normal(size=a.shape)) for a in (values, f, g)]
    got = jax.jvp(_interpolate, (values, f, g), tuple(tangents))
    want = jax.jvp(plain, (values, f, g), tuple(tangents))
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    assert float(jnp.abs(jax.jvp(lambda f: _interpolate(values, f, g), (f,),
                                 (jnp.ones_like(f),))[1][-2:]).max()) == 0  # held
    three = jax.jacfwd(lambda x: _interpolate(values * x[0], f * x[1], g * x[2]))(jnp.ones(3))
    np.testing.assert_allclose(three, jax.jacfwd(lambda x: plain(values * x[0], f * x[1],
                                                               g * x[2]))(jnp.ones(3)),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.grad(lambda v: _interpolate(v, f, g).sum())(values),
                               jax.grad(lambda v: plain(v, f, g).sum())(values),
                               rtol=1e-12, atol=1e-12)


def test_rate_table_columns_are_autodiffs_derivative(monkeypatch):
    """The table's forward-mode rule (a column per scalar leaf with a tangent, in chunks)
    gives what autodiff of the construction gives: for one leaf (the others carrying no
    tangent), for four tangents at once as a Jacobian takes them, and in reverse mode; the
    last chunk padded (a grid of 7 x 5 nodes, chunks of 4). Compared as rates, to rounding
    of the largest: in ln E a node where hardly a grain moves amplifies a rounding ~1e7-fold."""
    from jaxflow import _rate

    monkeypatch.setattr(_rate, "_TANGENT_CHUNK", 4)  # read when the table is made
    b = bed(d50_mm=50.0, particle_density_kgm3=2600.0, alpha0_mean_deg=23.0)
    nodes = _rate._table_nodes(per_decade=2, n_slope=5, decades=3)
    options = {"method": "quadrature", "n_alpha": 4, "n_time": 4}
    table = _rate._log_rate_table(nodes, options)
    plain = table.fun  # the construction itself, differentiated by autodiff
    smax = jnp.asarray(55 * DEG)
    x0 = jnp.array([float(b.alpha0.mean_rad), float(b.alpha0.sd_rad), float(b.grain.radius_m),
                    float(smax)])

    def of(f, x):  # the table's rates as a function of (mean, sd, radius, slope_max)
        bb = eqx.tree_at(lambda q: (q.alpha0.mean_rad, q.alpha0.sd_rad, q.grain.radius_m), b,
                         (x[0], x[1], x[2]))
        return jnp.exp(f(bb, x[3]))

    close = lambda a, w: np.testing.assert_allclose(a, w, rtol=1e-10,
                                                    atol=1e-10 * np.abs(w).max())
    # each compiled whole (run op by op, each small operation is compiled on its own)
    mean_only = lambda f: jax.jit(lambda x: jax.jvp(
        lambda m: of(f, jnp.concatenate([m, x[1:]])), (x[:1],), (jnp.ones(1),))[1])(x0)
    close(mean_only(table), mean_only(plain))  # the rest carry no tangent
    jacobian = lambda f: jax.jit(jax.jacfwd(lambda x: of(f, x)))(x0)
    close(jacobian(table), jacobian(plain))
    weights = jnp.asarray(np.random.default_rng(0).normal(size=nodes[0].shape))
    gradient = lambda f: jax.jit(jax.grad(lambda x: jnp.sum(weights * of(f, x))))(x0)
    close(gradient(table), gradient(plain))


@pytest.mark.xdist_group("rate_gradient")  # the kernel's gradient program is shared
def test_rate_table_gradients():
    """d E / d (tau, mean) through the table match central differences, and the table's
    d E / d mean matches the kernel's (the nodes carry the bed's parameters)."""
    b0 = bed(d50_mm=50.0, particle_density_kgm3=2600.0, alpha0_mean_deg=23.0)
    smax = jnp.asarray(55 * DEG)

    def e(mean, tau):
        b = eqx.tree_at(lambda x: x.alpha0.mean_rad, b0, mean)
        return _table_rates(b, smax, tau, jnp.asarray(0.5))

    mean, tau = jnp.asarray(23 * DEG), jnp.asarray(3000.0)
    g = jax.jit(jax.grad(e, argnums=(0, 1)))(mean, tau)
    for k, (arg, h) in enumerate(((mean, 1e-5), (tau, 1e-2))):
        args = [mean, tau]
        args[k] = arg + h
        up = e(*args)
        args[k] = arg - h
        fd = (up - e(*args)) / (2 * h)
        assert float(g[k]) == pytest.approx(float(fd), rel=1e-5)
    g_kernel = rate_and_grad(b0, tau, 0.5, mean, b0.alpha0.sd_rad)[1][2]  # d E / d mean
    assert float(g[0]) == pytest.approx(float(g_kernel), rel=5e-3)
