"""The slice runout against docs/verification.md B1-B6, conservation, stability and gradients."""

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calibrate.problem as cal_problem
import jaxflow as jf
import jaxflow.verification as jfv
from jaxflow._runout import deformation_work, energy_form_power

G = 9.81
DEG = math.pi / 180


params = jfv._params


incline = jfv.incline


# --- B1, B2, B6 (ODE cases): <= 1e-3 at default settings, shrinking with dt -------------------

def _worst(errors):
    return max(abs(v) for v in errors.values() if not isinstance(v, bool))


@pytest.mark.parametrize("case", [jfv.b1_energy_line, jfv.b2_voellmy_slope, jfv.b2_voellmy_flat,
                                  jfv.b6_mass_gain])
def test_ode_benchmarks(case):
    default = case()
    fine = case(dt_max_s=0.001)
    assert all(v for v in default.values() if isinstance(v, bool))
    # At the default step (the CFL criterion's) the first-order time error is ~1e-3: B6's
    # mass lags one step (a mass at rest erodes from its second step), B2's stop by part of
    # a step. Time-discretisation errors shrink with dt; B1's toe speed carries a ~4e-4
    # geometric part (the block's chord straddling the kink) that dt does not touch.
    assert _worst(default) <= 3e-3, default
    num = [k for k, v in default.items() if not isinstance(v, bool)]
    assert all(abs(fine[k]) <= abs(default[k]) + 5e-5 for k in num), (default, fine)
    assert any(abs(fine[k]) < abs(default[k]) / 2 for k in num), (default, fine)
    if case is jfv.b6_mass_gain:
        assert abs(default["mass_balance"]) < 1e-12


# --- B3 dam break and B4 parabolic cap: L1 <= 5 % at 200 slices, falling as slices double -------

@pytest.mark.parametrize("case", [jfv.b3_dam_break, jfv.b4_parabolic_cap])
def test_pde_benchmarks(case):
    coarse, default = case(100), case(200)
    for t in (k for k in coarse if k.startswith("L1")):
        assert default[t] <= 0.05, default
        assert default[t] < coarse[t], (coarse, default)


BLOCKS = dataclasses.replace(jfv.HYDROSTATIC, scheme="blocks")


def test_boundary_blocks_converge_at_first_order_without_a_checkerboard():
    """B3 with the velocities on DAN's boundary blocks: the depth error halves as the
    slices double (first order; the slices' falls ~1.6x), at 200 slices it is under half
    the slices', the odd-even part of depth and velocity is a fraction of theirs, and the
    front lags less (docs/verification.md, B3 convergence table)."""
    b100, b200, s200 = jfv.b3_dam_break(100, BLOCKS), jfv.b3_dam_break(200, BLOCKS), \
        jfv.b3_dam_break(200)
    for t in ("5 s", "10 s"):
        assert b100[f"L1({t})"] / b200[f"L1({t})"] > 1.9, (b100, b200)
        assert b200[f"L1({t})"] < 0.5 * s200[f"L1({t})"], (b200, s200)
        assert abs(b200[f"front({t})"]) < abs(s200[f"front({t})"]), (b200, s200)
    assert b200["zigzag_h(5 s)"] < 0.25 * s200["zigzag_h(5 s)"], (b200, s200)
    assert b200["zigzag_u(5 s)"] < 0.25 * s200["zigzag_u(5 s)"], (b200, s200)


ODD_EVEN = dataclasses.replace(jfv.HYDROSTATIC, odd_even_damping=1.0)


def test_odd_even_correction_damps_the_checkerboard_and_converges_at_first_order():
    """B3 on the slices with the interfaces' odd-even correction (`odd_even_damping = 1`,
    docs/model.md §2c): from 50 to 200 slices the depth error falls ~4x (first order; ~2.7x
    without), at 200 slices it is at most 0.6 of the plain slices', the odd-even part of
    the depth at most 0.3 of theirs, and the front lags no more (docs/verification.md, B3
    convergence table)."""
    c50, c200, s50, s200 = (jfv.b3_dam_break(n, cfg) for cfg, n in
                            ((ODD_EVEN, 50), (ODD_EVEN, 200), (jfv.HYDROSTATIC, 50),
                             (jfv.HYDROSTATIC, 200)))
    for t in ("5 s", "10 s"):
        assert c50[f"L1({t})"] / c200[f"L1({t})"] > 3.6, (c50, c200)
        assert s50[f"L1({t})"] / s200[f"L1({t})"] < 3.0, (s50, s200)
        assert c200[f"L1({t})"] < 0.6 * s200[f"L1({t})"], (c200, s200)
        assert abs(c200[f"front({t})"]) < abs(s200[f"front({t})"]), (c200, s200)
    assert c200["zigzag_h(5 s)"] < 0.3 * s200["zigzag_h(5 s)"], (c200, s200)


def test_odd_even_correction_leaves_a_held_deposit_alone():
    """A sheet on 10 deg whose depth alternates 0.2 / 0.3 m from slice to slice, held by
    20 deg basal friction: the correction (tapered to zero at rest) moves no interface.
    Settings it cannot take are refused by name."""
    path = incline(10 * DEG, 300.0)
    x = np.linspace(50.0, 70.0, 9)
    s0 = jf.initial_state(path, x, np.tile([0.2, 0.3], 4) * 2.5 / math.cos(10 * DEG))
    cfg = jf.RunoutConfig(t_end_s=5.0, n_saves=20, odd_even_damping=1.0)
    r = jf.simulate(path, s0, params(20.0, phi_deg=35.0), cfg)
    assert bool(r.stopped) and float(r.runout_distance_m) == 0.0
    np.testing.assert_array_equal(np.asarray(r.final.x), np.asarray(s0.x))
    for bad in ({"odd_even_damping": -1.0}, {"odd_even_damping": 1.5},
                {"odd_even_damping": 0.5, "cfl": 0.6},
                {"odd_even_damping": 1.0, "scheme": "blocks", "energy_form": False}):
        with pytest.raises(ValueError, match="odd_even_damping"):
            jf.RunoutConfig(**bad)


def test_graded_source_slices_let_the_front_keep_up():
    """`graded_fractions`: shares summing to 1, symmetric, growing from the ends to the
    middle, the end share as asked; bad requests refused. On B3 the lag is set by the end
    slice's mass: 50 blocks whose end slices hold 1/800 of the reservoir keep up as 800
    equal ones do (-10 % at 5 s), well ahead of 200 equal ones (-18 %), with half their
    depth error."""
    from jaxflow._runout import graded_fractions

    w = graded_fractions(30, 1 / 800)
    assert w.sum() == pytest.approx(1.0, abs=1e-12) and w[0] == pytest.approx(1 / 800, rel=1e-9)
    np.testing.assert_allclose(w, w[::-1], rtol=1e-12)
    assert np.all(np.diff(w[:15]) > 0)
    np.testing.assert_array_equal(graded_fractions(30), np.full(30, 1 / 30))
    for n, f in ((30, 0.1), (30, -1e-3), (2, 0.1)):
        with pytest.raises(ValueError, match="end_fraction"):
            graded_fractions(n, f)
    rear = graded_fractions(30, 1 / 900, "rear")  # the rear alone: growing to the middle
    assert rear.sum() == pytest.approx(1.0, abs=1e-12) and rear[0] == pytest.approx(1 / 900)
    assert np.all(np.diff(rear[:16]) > 0) and np.all(rear[15:] == rear[15])
    with pytest.raises(ValueError, match="graded_ends must be one of"):
        graded_fractions(30, 1 / 900, "front")
    g50, b200 = jfv.b3_dam_break(50, BLOCKS, 1 / 800), jfv.b3_dam_break(200, BLOCKS)
    for t in ("5 s", "10 s"):
        assert abs(g50[f"front({t})"]) < 0.6 * abs(b200[f"front({t})"]), (g50, b200)
        assert g50[f"L1({t})"] < 0.75 * b200[f"L1({t})"], (g50, b200)


@pytest.mark.parametrize("theta_deg, delta_deg", [(22.0, 21.0), (30.0, 20.0)])
def test_graded_blocks_keep_the_front_within_3_percent(theta_deg, delta_deg):
    """B3 and its 30/20 deg variant on 200 blocks whose end slices hold 1/N^2 of the
    reservoir (docs/model.md §2b): the front within 3 % of its travel at 5 and 10 s, the
    fan's depth L1 under 1.5x the floor of 200 equal slices, and both halving from 100
    slices (first order; docs/verification.md, "The front's convergence")."""
    b100, b200 = (jfv.b3_dam_break(n, BLOCKS, 1 / n**2, theta_deg, delta_deg) for n in (100, 200))
    for t in ("5 s", "10 s"):
        assert abs(b200[f"front({t})"]) < 0.03, b200
        assert b200[f"L1({t})"] < 1.5 * b200[f"uniform floor({t})"], b200
        assert abs(b100[f"front({t})"] / b200[f"front({t})"]) > 1.8, (b100, b200)
        assert b100[f"L1({t})"] / b200[f"L1({t})"] > 1.8, (b100, b200)


# --- B5 earth-pressure coefficients --------------------------------------------------------------

def test_b5_coefficients():
    sh = lambda p, d: jf.earth_pressure_coefficients(jnp.asarray(p * DEG), jnp.asarray(d * DEG),
                                                     "savage_hutter")
    rk = lambda p: jf.earth_pressure_coefficients(jnp.asarray(p * DEG), kind="rankine")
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


@pytest.mark.parametrize("dt_max_s", [0.02, 0.2])
@pytest.mark.parametrize("u0", [(6.0, 0.01, -3.0), (-3.0, 0.01, 6.0)])
def test_energy_term_tangent_is_bounded_near_rest(dt_max_s, u0):
    """A nearly resting slice between thick (150 m) neighbours that work on it: the step's
    tangent d u_new / d u stays within 1 + dt / tau (module docstring, item 4). With the bare
    blend speed (tau = 0) the same step amplifies 2-11x: Yigong's tangents grew by 1e140."""
    from jaxflow._runout import step

    path = jf.FlowPath.from_profile([0.0, 5000.0], [0.0, 0.0], cell_size_m=50.0, width_m=100.0)
    s0 = jf.initial_state(path, jnp.array([1000.0, 1200.0, 1400.0, 1600.0]),
                          jnp.full(3, 150.0 * 200 * 100))
    p = params(2.0, xi=500.0, phi_deg=13.0, rho=2039.0)

    def amplification(tau):
        cfg = jf.RunoutConfig(dt_max_s=dt_max_s, cfl=100.0, energy_time_s=tau)
        f = lambda u: step(path, p, cfg, eqx.tree_at(lambda s: (s.u, s.t), s0,
                                                     (u, jnp.asarray(1.0)))).u
        jac = jax.jit(jax.jacfwd(f))(jnp.asarray(u0))
        assert np.all(np.isfinite(jac))
        return float(np.max(np.sum(np.abs(np.asarray(jac)), axis=1)))

    assert amplification(1.0) <= 1 + 1.05 * dt_max_s / 1.0
    if u0[0] > 0 or dt_max_s < 0.1:  # (the other is held by friction at 0.2 s)
        assert amplification(0.0) > 1.15


@pytest.mark.parametrize("newton", [0, 2])
def test_interslice_coupling_is_stable_far_beyond_the_explicit_limit(newton):
    """Three 1 m slices, 2 m deep, moving together within the earth-pressure transition:
    at dt = 50 ms the explicit step's stability number dt * lambda_k is ~50 (it needed
    < 2); the implicit step's tangent (linearly implicit, or with two Newton steps) has no
    eigenvalue above 1, and a relative disturbance decays without changing sign (no
    chatter)."""
    from jaxflow._runout import step

    path = jf.FlowPath.from_profile([0.0, 400.0], [0.0, 0.0], cell_size_m=1.0, width_m=10.0)
    s0 = jf.initial_state(path, jnp.array([50.0, 51.0, 52.0, 53.0]), jnp.full(3, 20.0), 5.0)
    p = params(5.0, xi=500.0)
    cfg = jf.RunoutConfig(dt_max_s=0.05, cfl=100.0, curvature=False, energy_form=False,
                          implicit_newton=newton)
    at = lambda u: eqx.tree_at(lambda s: (s.u, s.t), s0, (u, jnp.asarray(1.0)))
    u = jnp.array([5.0, 4.9995, 4.999])  # slightly compressed: k on its steep, passive side
    one = jax.jit(lambda v: step(path, p, cfg, at(v)))
    new = one(u)
    assert float(new.max_stiffness) > 40
    jac = np.asarray(jax.jit(jax.jacfwd(lambda v: one(v).u))(u))
    assert np.all(np.isfinite(jac))
    assert np.max(np.abs(np.linalg.eigvals(jac))) <= 1 + 1e-9
    kick = one(u.at[1].add(1e-4)).u - new.u
    assert 0 < float(kick[1]) < 1e-4


@functools.cache
def _three_links():
    """Three 20 t carriers on two 1 m links of p_unit 1e5 N under item 3's transition
    (phi 35 deg, Rankine), for `test_newton_steps_solve_the_implicit_step`: the masses, the
    link force, its potential, and two programs compiled once for every case, the implicit
    step's residual(v, u, acc, dt) and `numerics.implicit_newton` = n Newton steps,
    steps(u, acc, dt, n) (run op by op, each small operation is compiled on its own)."""
    from jaxflow._runout import (
        _k_potential,
        _k_transition,
        _link_force_net,
        _newton_steps,
        earth_pressure_coefficients,
    )

    prm = jf.RunoutParams.from_units(basal_friction_deg=20.0, internal_friction_deg=35.0,
                                     unit_weight_knm3=20.0)
    cfg = jf.RunoutConfig()
    k_a, k_p = earth_pressure_coefficients(prm.internal_friction_rad, None, "rankine")
    mass, gap, p_unit = jnp.full(3, 2e4), jnp.ones(2), jnp.full(2, 1e5)

    def link(v):
        k, dk_dc = _k_transition(prm, cfg, k_a, k_p, -(v[1:] - v[:-1]) / gap)
        return k * p_unit, p_unit * dk_dc / gap

    potential = lambda v: jnp.sum(_k_potential(prm, cfg, k_a, k_p, v[1:] - v[:-1], gap,
                                               p_unit))
    residual = jax.jit(lambda v, u, acc, dt: mass * (v - u) - dt * (
        mass * acc + _link_force_net(link(v)[0])))
    steps = jax.jit(lambda u, acc, dt, n: _newton_steps(
        jf.RunoutConfig(implicit_newton=n), mass, u, acc, jnp.zeros(()), link, potential, dt),
        static_argnums=3)
    return mass, link, potential, residual, steps


@pytest.mark.parametrize("n", [1, 2, 7])
def test_interface_velocities_rule_is_the_formulas_derivative(n):
    """The mass-weighted interface velocities have their own forward-mode rule (the
    neighbours' sums of the tangents in memory, `_pair_sums`): it gives autodiff's
    derivative of the formula, in forward and reverse mode and with three tangents at once,
    for one slice, two, and seven with a pair of slices without mass."""
    from jaxflow._runout import _interface_values_mw

    plain = _interface_values_mw.fun  # the formula itself, differentiated by autodiff
    rng = np.random.default_rng(5)
    u = jnp.asarray(rng.normal(size=n))
    m = jnp.asarray(rng.uniform(0.5, 2.0, n))
    if n == 7:
        m = m.at[2].set(0.0).at[3].set(0.0)  # a pair with no mass
    tangents = tuple(jnp.asarray(rng.normal(size=n)) for _ in range(2))
    for a, b in zip(jax.jvp(_interface_values_mw, (u, m), tangents),
                    jax.jvp(plain, (u, m), tangents), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    weights = jnp.arange(n + 1.0)
    loss = lambda f: lambda u, m: jnp.sum(jnp.sin(f(u, m)) * weights)
    for a, b in zip(jax.grad(loss(_interface_values_mw), (0, 1))(u, m),
                    jax.grad(loss(plain), (0, 1))(u, m), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    three = lambda f: jax.jacfwd(lambda x: f(u * x[0], m * x[1] + x[2]))(jnp.ones(3))
    np.testing.assert_allclose(three(_interface_values_mw), three(plain), rtol=1e-13,
                               atol=1e-15)


def _implicit_root(u, acc, dt):
    """The root of the implicit step's residual (scipy)."""
    from scipy.optimize import root

    residual = _three_links()[3]
    return root(lambda v: np.asarray(residual(jnp.asarray(v), u, acc, dt)) / 1e4,
                np.asarray(u), tol=1e-14).x


@pytest.mark.xdist_group("three_links")  # one worker compiles `_three_links`'s programs
@pytest.mark.parametrize("u, acc, dt", [([5.0, 5.2, 5.4], [4.0, 0.0, -4.0], 0.1),
                                        ([5.0, 5.5, 6.0], [4.0, 0.0, -4.0], 0.5),
                                        ([5.0, 5.05, 5.1], [1.0, 0.0, -1.0], 0.1)])
def test_newton_steps_solve_the_implicit_step(u, acc, dt):
    """Links that start saturated in extension (k = k_a, flat tangent) and are driven into
    compression within one step. The linearly implicit step overshoots into compression
    in the first two cases (the exact implicit step hardly compresses); Newton steps with
    the line search (`numerics.implicit_newton`) converge to the root of the step's
    residual, and the potential they minimise has the link force as its slope."""
    from jaxflow._runout import ARMIJO_STEPS, _implicit_increment, _link_force_net

    mass, link, potential, residual, steps = _three_links()
    u, acc, dt = jnp.asarray(u), jnp.asarray(acc), jnp.asarray(dt)
    exact = _implicit_root(u, acc, dt)
    f, c = link(u)
    linear = u + _implicit_increment(mass, c, jnp.zeros(()), acc + _link_force_net(f) / mass, dt)
    newton = lambda n: steps(u, acc, dt, n)
    np.testing.assert_allclose(newton(6), exact, atol=1e-9)
    np.testing.assert_allclose(np.asarray(residual(newton(6), u, acc, dt)), 0.0, atol=1e-6)
    v = u + jnp.array([0.0, 0.03, 0.1])
    np.testing.assert_allclose(jax.grad(potential)(v), -_link_force_net(link(v)[0]),
                               rtol=1e-9, atol=1e-6)
    err = lambda v: float(np.max(np.abs(np.asarray(v) - exact)))
    assert err(newton(3)) < 0.1 * err(linear)
    # the first Newton step is the linearly implicit one, at a length the line search chose
    moved = lambda v: (np.asarray(v) - np.asarray(u))[::2]  # the middle carrier stays put
    ratio = moved(newton(1)) / moved(linear)
    assert np.min(np.abs(ratio[:, None] - np.asarray(ARMIJO_STEPS)), axis=1).max() < 1e-12
    if float(np.diff(exact)[0]) > 0 and float(acc[0]) > 2:  # the overshoot cases
        assert float(np.diff(np.asarray(linear))[0]) < 0 < float(np.diff(exact)[0])
    # the tangent is the implicit function's at the last iterate: converged, it is the
    # exact root's derivative in the driving accelerations (central differences of
    # scipy's root)
    tangent = np.asarray(jax.jacfwd(lambda a: steps(u, a, dt, 6))(acc))
    h = 1e-5
    fd = np.stack([(_implicit_root(u, acc.at[k].add(h), dt)
                    - _implicit_root(u, acc.at[k].add(-h), dt)) / (2 * h)
                   for k in range(3)], axis=1)
    np.testing.assert_allclose(tangent, fd, rtol=1e-5, atol=1e-7)


def test_newton_steps_keep_tsing_shan_converged_at_twice_the_cfl():
    """At C = 0.4 the linearly implicit step is kicked through the active/passive
    transition at ~36 s on Tsing Shan (runout +1.6 % off the reference, its station speed
    +29 %: docs/benchmarks.md); with two Newton steps its runout and volume stay within
    0.3 % and the station speed within 0.5 % of the converged reference (dt_max 2 ms,
    C = 0.05: 359.10 m, 9584 m3, 5.012 m/s at 350 m; `python benchmarks/accuracy.py`), in
    half the steps of the default C = 0.2 (whose errors are 0.12, 0.18 and 0.19 %)."""
    from pathlib import Path

    s = jf.scene.load(Path(__file__).parent.parent / "cases" / "tsing_shan_1990.toml")
    s = s.with_overrides(["numerics.cfl=0.4", "numerics.implicit_newton=2"])
    path = s.path()
    r = jf.simulate(path, s.initial_state(path), s.params(), s.config())
    assert abs(float(r.runout_distance_m) / 359.10 - 1) < 3e-3
    assert abs(float(r.final_volume_m3) / 9584.0 - 1) < 3e-3
    assert abs(float(r.front_speed_at(350.0)) / 5.012 - 1) < 5e-3
    assert int(r.steps_taken) < 3000  # 5305 at the default C = 0.2


def test_the_volumes_error_in_n_is_the_rear_and_graded_or_extrapolated_ends_reduce_it():
    """With equal slices the eroded volume grows with N, mostly at the mass's rear: the rear
    interface moves with the rear slice's mean velocity, while a finer mass stretches a
    tail over the bed behind it (docs/benchmarks.md, "Graded end slices with Newton
    steps"). End slices of 1/N^2 of the source resolve the ends. On the small twin scene
    (rolling law, Newton steps): 16 equal slices erode 7.6 % more than 8, two thirds of it
    in the rear quarter of the source; 8 graded slices give the volume and runout of 16
    graded ones within 0.5 %, and 8 slices graded at the rear alone
    (`source.graded_ends = "rear"`) their volume within 1 %. A rear end that moves with the
    slices' velocities extrapolated to it (`numerics.extrapolated_ends = "rear"`, docs/
    model.md §2 item 2) lets 8 equal slices stretch the tail as 16 do: their volumes agree
    within 1 %."""
    from pathlib import Path

    base = jf.scene.load(Path(__file__).parent / "data" / "twin_small.toml")

    def run(n, graded, ends="both", extrapolated="none"):
        s = base.with_overrides([f"source.n_slices={n}", "numerics.implicit_newton=4",
                                 f"source.end_fraction={1 / n**2 if graded else 0.0!r}",
                                 f"source.graded_ends={ends!r}",
                                 f"numerics.extrapolated_ends={extrapolated!r}"])
        r = jf.simulate(s.path(), s.initial_state(), s.params(), s.config())
        assert not bool(r.ran_out_of_steps)
        return r

    eq8, eq16, g8, g16 = run(8, False), run(16, False), run(8, True), run(16, True)
    gain = np.asarray(eq16.final.volume).reshape(8, 2).sum(1) - np.asarray(eq8.final.volume)
    assert gain.sum() > 0.05 * float(eq8.final_volume_m3)
    assert gain[:2].sum() > 0.5 * gain.sum()  # the rear quarter of the source
    for k in ("final_volume_m3", "runout_distance_m"):
        assert abs(float(getattr(g8, k)) / float(getattr(g16, k)) - 1) < 5e-3, k
    assert float(g8.final_volume_m3) > float(eq16.final_volume_m3)
    rear8 = run(8, True, "rear")
    assert abs(float(rear8.final_volume_m3) / float(g16.final_volume_m3) - 1) < 1e-2
    stretched8 = run(8, False, extrapolated="rear")
    assert abs(float(stretched8.final_volume_m3) / float(eq16.final_volume_m3) - 1) < 1e-2


def test_extrapolated_ends_follow_a_linear_velocity_field_and_never_turn_back():
    """`extrapolated_ends` (docs/model.md §2 item 2): on a stretching linear velocity field
    the free ends take its value at the end interfaces; a compressing end keeps its slice's
    velocity; a slowing rear end stops at zero rather than turn back, and an end slice at
    rest keeps its end still; the front is the mirrored mass's rear, so a symmetric heap
    spreads as its mirror image; and one slice has nothing to extrapolate from."""
    from jaxflow._runout import _slice_interfaces

    interfaces = np.cumsum([0.0, 1.0, 3.0, 2.0, 4.0])
    length = jnp.asarray(np.diff(interfaces))
    line = lambda x: 2.0 + 0.5 * x
    u = jnp.asarray(line((interfaces[1:] + interfaces[:-1]) / 2))
    m = jnp.ones(4)
    both = jf.RunoutConfig(extrapolated_ends="both")
    u_if = _slice_interfaces(both, u, m, length)
    np.testing.assert_allclose([u_if[0], u_if[-1]], line(interfaces[[0, -1]]), rtol=1e-14)
    rear_only = _slice_interfaces(jf.RunoutConfig(extrapolated_ends="rear"), u, m, length)
    np.testing.assert_allclose([rear_only[0], rear_only[-1]], [u_if[0], u[-1]], rtol=1e-14)
    np.testing.assert_array_equal(_slice_interfaces(jf.RunoutConfig(), u, m, length)[1:-1],
                                  u_if[1:-1])  # the inner interfaces are item 2's means
    compressing = _slice_interfaces(both, u[::-1], m, length)
    np.testing.assert_array_equal([compressing[0], compressing[-1]], [u[-1], u[0]])
    slowing = _slice_interfaces(both, jnp.array([0.05, 5.0, 6.0, 0.0]), m, length)
    assert float(slowing[0]) == 0.0 and float(slowing[-1]) == 0.0
    at_rest = _slice_interfaces(both, jnp.array([0.0, 5.0, -1.0, 0.0]), m, length)
    assert float(at_rest[0]) == 0.0 and float(at_rest[-1]) == 0.0  # neighbours moving away
    upslope = _slice_interfaces(both, jnp.array([-4.0, -3.0, -2.0, -1.5]), m, length)
    np.testing.assert_allclose([upslope[0], upslope[-1]], [-4.0 - 1 / 4, -1.5 + 4 / 6 * 0.5],
                               rtol=1e-14)  # stretching while moving upslope
    one = _slice_interfaces(both, jnp.array([3.0]), jnp.ones(1), jnp.ones(1))
    np.testing.assert_array_equal(one, [3.0, 3.0])

    path = jf.FlowPath.from_profile([0.0, 400.0], [0.0, 0.0], cell_size_m=1.0)
    xi = np.linspace(-1, 1, 13)
    s0 = jf.initial_state(path, 200.0 + 20.0 * xi, np.diff(xi - xi**3 / 3) * 240.0)  # 12 m
    r = jf.simulate(path, s0, params(15.0, phi_deg=30.0),
                    jf.RunoutConfig(extrapolated_ends="both", t_end_s=8.0, n_saves=8))
    x, u_saved = np.asarray(r.x), np.asarray(r.u)
    assert float(r.final.x[-1] - r.final.x[0]) > 44.0  # it spread
    np.testing.assert_allclose(x[:, ::-1], 400.0 - x, atol=1e-9)
    np.testing.assert_allclose(u_saved[:, ::-1], -u_saved, atol=1e-9)


def test_extrapolated_ends_are_for_the_slices():
    with pytest.raises(ValueError, match="extrapolated_ends"):
        _blocks(extrapolated_ends="rear")
    with pytest.raises(ValueError, match="extrapolated_ends"):
        jf.RunoutConfig(extrapolated_ends="front")


def _primitives(jaxpr) -> list[str]:
    """Every primitive of a jaxpr, those of its inner jaxprs (conditionals' branches,
    loops' bodies, nested jits, custom rules' primal) included."""
    names = []
    for eqn in jaxpr.eqns:
        names.append(eqn.primitive.name)
        for value in eqn.params.values():
            for inner in value if isinstance(value, (tuple, list)) else (value,):
                inner = getattr(inner, "jaxpr", inner)
                if hasattr(inner, "eqns"):
                    names += _primitives(inner)
    return names


# (option, its value when on, a primitive that only the effect brings, if one does)
EFFECTS = [("law", jf.ConstantRate(jnp.asarray(1e-4)), "scatter-add"),
           ("implicit_newton", 4, None), ("curvature", True, None),
           ("odd_even_damping", 1.0, None), ("rheology", "voellmy", None),
           ("extrapolated_ends", "rear", None), ("hold_speed_mps", 1e-3, None),
           ("energy_form", True, None)]


@pytest.mark.parametrize("option, on, marker", EFFECTS, ids=[e[0] for e in EFFECTS])
def test_an_effect_switched_off_is_absent_from_the_step(option, on, marker):
    """The project's third demand: an effect switched off is not in the traced step at all
    (not multiplied by zero). Off, the step's program has fewer operations than on, and
    none of the primitives that only the effect brings (the erosion bookkeeping's
    scatter for the entrainment law)."""
    from jaxflow._runout import step

    path = incline(30 * DEG, length_m=300.0)
    s0 = jf.uniform_source(path, 20.0, 60.0, 400.0, 8)
    off_cfg = jf.RunoutConfig(rheology="coulomb", curvature=False, energy_form=False)
    law = jf.ConstantRate(jnp.asarray(1e-4))
    base = params(25.0, law=None if option == "law" else law)

    def traced(cfg, p):
        return _primitives(jax.make_jaxpr(lambda q: step(path, q, cfg, s0))(p).jaxpr)

    if option == "law":
        off, with_on = traced(off_cfg, base), traced(off_cfg, params(25.0, law=on))
    else:
        off = traced(off_cfg, base)
        with_on = traced(dataclasses.replace(off_cfg, **{option: on}), base)
    assert len(off) < len(with_on), (option, len(off), len(with_on))
    if marker is not None:
        assert marker in with_on and marker not in off


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_the_loops_packed_state_unpacks_to_the_state_exactly(dtype):
    """`simulate`'s loops carry the scalars in one vector: every field comes back with its
    value and dtype, infinities, flags and a step count included."""
    from jaxflow._runout import _SCALARS, _packed, _unpacked

    path = incline(30 * DEG, length_m=200.0)
    s = jf.initial_state(path, jnp.linspace(10.0, 20.0, 4, dtype=dtype),
                         jnp.ones(3, dtype=dtype))
    s = dataclasses.replace(s, stopped=jnp.asarray(True), steps=jnp.asarray(123457, jnp.int32),
                            t=jnp.asarray(12.345678, dtype), max_rate=jnp.asarray(-0.0, dtype))
    back = jax.jit(lambda s: _unpacked(_packed(s), s))(s)
    assert set(_SCALARS) | {"x", "u", "volume", "z_bed", "rate", "peaks"} == {
        f.name for f in dataclasses.fields(s)}
    for f in dataclasses.fields(s):
        a, b = getattr(s, f.name), getattr(back, f.name)
        if a is None:
            assert b is None
            continue
        assert a.dtype == b.dtype, f.name
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f.name)
    assert np.isinf(back.min_dt) and bool(back.stopped) and not bool(back.held_all)


def test_prepare_builds_the_rate_table_once():
    """`prepare` turns the rolling law into its rate table, and leaves a prepared law (or
    one with nothing to prepare) as it is, without a program of its own."""
    from pathlib import Path

    s = jf.scene.load(Path(__file__).parent.parent / "cases" / "tsing_shan_1990.toml")
    path, params = s.path(), s.params()
    assert params.law.needs_preparing
    prepared = jf.prepare(path, params)
    assert isinstance(prepared.law, jf.TabulatedRollingLaw)
    assert not prepared.law.needs_preparing
    assert jf.prepare(path, prepared) is prepared
    plain = s.with_overrides(["entrainment.law=\"none\""]).params()
    assert jf.prepare(path, plain) is plain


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
    path = jf.FlowPath.from_profile(xs, zs, cell_size_m=2.0, erodible_zones=[(80, 600, layer)],
                                width_m=8.0)
    s0 = jf.uniform_source(path, 10.0, 50.0, 400.0, 12)
    p = jf.RunoutParams.from_units(basal_friction_deg=22, turbulence_ms2=300,
                                   internal_friction_deg=35, unit_weight_knm3=20,
                                   bulking_ratio=1.2, law=jf.RollingLaw(BED))
    cfg = jf.RunoutConfig(t_end_s=120.0, n_saves=240)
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
    # The bookkeeping's window (`bed_windows`) changes nothing: windows of 8, 32, 128 cells
    # and the whole bed (the footprint grows from 20 cells past 32), or the whole bed always.
    extent = np.ptp(np.floor(np.asarray(r.x) / 2.0), axis=1)
    assert extent[0] < 32 < extent.max()
    for cells in (8, 0):
        other = jf.simulate(path, s0, p, dataclasses.replace(cfg, bed_window_cells=cells))
        np.testing.assert_allclose(other.z_bed, r.z_bed, rtol=0, atol=1e-12)
        np.testing.assert_allclose(other.x, r.x, rtol=0, atol=1e-9)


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
    jac = jax.jit(jax.jacfwd(f, argnums=(0, 1)))(base.basal_friction_rad, base.turbulence_ms2)
    assert _finite(jac)


def test_mass_on_gentle_slope_does_not_move():
    """A thin sheet (0.3 m over 20 m) on 10 deg with 20 deg basal friction: the end slices'
    earth pressure (P/m = k g h / 2b ~ 0.25 m/s^2) is below the friction margin
    g (cos tan(phi_b) - sin) = 1.8 m/s^2, so nothing moves. (A thick block with vertical
    faces is not in equilibrium: its front face collapses, as it should.)"""
    path = incline(10 * DEG, 300.0)
    s0 = jf.uniform_source(path, 50.0, 70.0, 6.0, 8)
    base = params(20.0, phi_deg=35.0)
    cfg = jf.RunoutConfig(t_end_s=5.0, n_saves=20)
    r = jf.simulate(path, s0, base, cfg)
    assert bool(r.stopped) and float(r.runout_distance_m) == 0.0
    np.testing.assert_array_equal(np.asarray(r.final.x), np.asarray(s0.x))
    assert _finite(r)
    _check_grad_finite(path, s0, base, cfg)


def test_v_shaped_valley_oscillates_and_settles():
    path = jf.FlowPath.from_profile([0, 200, 400], [100, 0, 100], cell_size_m=1.0)
    s0 = jf.uniform_source(path, 20.0, 40.0, 60.0, 6)
    base = params(4.0, xi=2000.0)
    cfg = jf.RunoutConfig(t_end_s=400.0, n_saves=800)
    r = jf.simulate(path, s0, base, cfg)
    assert _finite(r)
    v = np.asarray(r.u[:, -1])
    assert np.sum(np.diff(np.sign(v[np.abs(v) > 0.05])) != 0) >= 2  # back and forth
    assert bool(r.stopped)
    centre = float(jnp.mean(r.final.x))
    assert abs(centre - 200.0) < 60.0  # settled near the bottom of the V
    # The front passes a station on the far side more than once: its speed there is read
    # where it first arrives, by the summary and the calibration residuals alike.
    fx, fv = np.asarray(r.front_x), np.abs(v)
    station = 0.5 * (float(fx[-1]) + float(fx.max()))  # passed going up, then coming back
    first = int(np.argmax(fx >= station))
    assert np.sum(np.diff(np.sign(fx - station)) != 0) >= 2, "the front passes the station once"
    w = (station - fx[first - 1]) / (fx[first] - fx[first - 1])
    expected = fv[first - 1] + w * (fv[first] - fv[first - 1])
    assert float(r.front_speed_at(station)) == pytest.approx(expected, rel=1e-9)
    obs = [cal_problem.Observation("front_velocity_mps", 1.0, 1.0, station)]
    assert float(cal_problem.simulated_outputs(r, obs)[0]) == float(r.front_speed_at(station))


def test_end_at_stop_freezes_the_quiet_mass():
    """`end_at_stop`: the V valley's mass goes quiet (kinetic energy below 1e-3 of its peak
    for 5 s) at ~48 s while still rocking at ~0.1 m/s, and is held only at ~164 s. Ended at
    the stop, the run is the full run's up to the stop and frozen after it, with fewer steps
    and no 'ran out of steps'."""
    path = jf.FlowPath.from_profile([0, 200, 400], [100, 0, 100], cell_size_m=1.0)
    s0 = jf.uniform_source(path, 20.0, 40.0, 60.0, 6)
    base = params(4.0, xi=2000.0)
    full = jf.simulate(path, s0, base, jf.RunoutConfig(t_end_s=400.0, n_saves=800))
    cfg = jf.RunoutConfig(t_end_s=400.0, n_saves=800, end_at_stop=True)
    ended = jf.simulate(path, s0, base, cfg)
    t_stop, t_end = float(ended.final.t_stop), float(ended.final.t)
    assert bool(ended.stopped) and not bool(ended.final.held_all) and bool(full.final.held_all)
    assert t_stop + cfg.stop_hold_s <= t_end <= t_stop + cfg.stop_hold_s + 0.5
    assert int(ended.steps_taken) < int(full.steps_taken) / 3
    assert not bool(ended.ran_out_of_steps) and _finite(ended)
    before = np.asarray(full.t) < t_stop
    # two programs: the same steps, though XLA may fuse and round them apart in the last bit
    np.testing.assert_allclose(np.asarray(ended.x)[before], np.asarray(full.x)[before],
                               rtol=1e-12, atol=1e-9)
    after = np.asarray(ended.t) > t_end
    np.testing.assert_array_equal(np.asarray(ended.x)[after],
                                  np.broadcast_to(np.asarray(ended.final.x),
                                                  (int(after.sum()), ended.x.shape[1])))
    # with erosion at rest the stopped heap keeps eroding: nothing is frozen
    assert not dataclasses.replace(cfg, erosion_at_rest=True).freezes_when_stopped


def test_cliff_onto_flat_ground():
    path = jf.FlowPath.from_profile([0, 50, 50 + 300 / math.tan(60 * DEG), 2000],
                                [300, 300, 0, 0], cell_size_m=2.0)
    s0 = jf.uniform_source(path, 10.0, 49.0, 2000.0, 10)
    base = params(25.0, xi=500.0)
    cfg = jf.RunoutConfig(t_end_s=200.0, n_saves=200)
    r = jf.simulate(path, s0, base, cfg)
    assert _finite(r) and bool(r.stopped)
    assert float(r.runout_distance_m) > 200.0
    _check_grad_finite(path, s0, base, jf.RunoutConfig(t_end_s=20.0, n_saves=40))


def test_thinning_slice_and_end_of_profile():
    """A frictionless-ish spreading mass: the front slice thins towards zero and runs past
    the end of the profile, onto the documented flat continuation."""
    path = incline(20 * DEG, 300.0)
    s0 = jf.depth_source(path, np.linspace(10, 40, 9), np.array([2, 2, 2, 2, 2, 2, 2, 1e-4]))
    base = params(1.0, xi=2000.0)
    cfg = jf.RunoutConfig(t_end_s=40.0, n_saves=80)
    r = jf.simulate(path, s0, base, cfg)
    assert _finite(r)
    assert bool(r.reached_end)
    assert float(jnp.min(r.height)) > 0.0
    _check_grad_finite(path, s0, base, jf.RunoutConfig(t_end_s=10.0, n_saves=20))


def test_dt_at_the_stability_limit():
    path = incline(30 * DEG, 600.0)
    s0 = jf.uniform_source(path, 10.0, 40.0, 300.0, 10)
    base = params(20.0)
    cfg = jf.RunoutConfig(cfl=1.0, dt_max_s=1.0, t_end_s=30.0, n_saves=30)
    r = jf.simulate(path, s0, base, cfg)
    assert _finite(r)
    assert float(r.final.min_dt) < 1.0  # the criterion, not dt_max, set the step
    assert np.all(np.diff(np.asarray(r.x), axis=1) > 0)  # slices stay ordered


# --- gradients ------------------------------------------------------------------------------------

# Forward- and reverse-mode derivatives of a run with the rolling law against central
# differences: tests/test_calibrate.py, test_derivatives_match_finite_differences (on the
# twin scene, through the programs the calibration runs).


def test_numpy_baseline_is_the_same_step_loop():
    """benchmarks/numpy_baseline.py (the NumPy port `jaxflow bench` times against) gives the
    same state as jaxflow after 300 steps with erosion: the speed-up compares like with like."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))
    import bench
    import numpy_baseline

    case = bench.numpy_case(t_end=20.0)
    ours = bench.run_jaxflow_case(case)
    base = numpy_baseline.run(**case)[:4]
    for a, b in zip(ours, base):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-10, atol=1e-10)
    assert np.sum(base[2]) > np.sum(case["volume"])  # it did erode


# --- readings of the thesis (docs/model.md §2): options, each against its own definition -----

def test_flow_depth_readings_on_a_uniform_slope():
    """[5-14] as written divides by the horizontal extent: on a uniform slope that depth is
    the slope-normal depth / cos(theta)."""
    from jaxflow._runout import slice_geometry

    theta = 30 * DEG
    path = jfv.incline(theta, 200.0, cell_m=2.0, width_m=5.0)
    x = jnp.linspace(20.0, 60.0, 5)
    _, length, dx, _ = slice_geometry(path, path.z0, x)
    volume = jnp.full(4, 100.0)
    normal = jf.flow_depth(jf.RunoutConfig(), volume, 5.0, length, dx)
    horizontal = jf.flow_depth(jf.RunoutConfig(flow_depth="horizontal"), volume, 5.0, length, dx)
    np.testing.assert_allclose(normal, 100.0 / (5.0 * 10.0 / math.cos(theta)), rtol=1e-12)
    np.testing.assert_allclose(horizontal, normal / math.cos(theta), rtol=1e-12)


def _gliding_slice():
    """One 10 m slice at 5 m/s on flat erodible ground, frictionless, gaining mass at a
    tiny constant rate with a large bulking ratio: (path, state, params)."""
    path = jf.FlowPath.from_profile([0.0, 1000.0], [0.0, 0.0], cell_size_m=2.0,
                                erodible_zones=[(0.0, 1000.0, 5.0)])
    s0 = jf.initial_state(path, [100.0, 110.0], [50.0], velocity_mps=5.0)
    p = jf.RunoutParams.from_units(basal_friction_deg=0.0, internal_friction_deg=35,
                                   unit_weight_knm3=20, bulking_ratio=2000.0,
                                   law=jf.ConstantRate(jnp.asarray(1e-5)))
    return path, s0, p


@pytest.mark.parametrize("reading", ["at_rest", "energy", "free"])
def test_entrained_momentum_readings_on_one_slice(reading):
    """One frictionless slice gliding on flat erodible ground at a constant entrainment
    rate: m u is conserved with `at_rest`, m u^2 with `energy` (so for a small gain it loses
    half the speed `at_rest` does), u with `free`. The gain comes from a large bulking
    ratio on a tiny rate, so that the trench the slice digs under itself (whose back slope
    slows it by ~1e-6 of its speed here) is negligible beside the inclusion's effect."""
    path, s0, p = _gliding_slice()
    cfg = jf.RunoutConfig(rheology="coulomb", entrained_momentum=reading, t_end_s=1.0,
                          n_saves=4)
    r = jf.simulate(path, s0, p, cfg)
    gain = float(r.final_volume_m3) / 50.0
    assert gain > 1.003 and abs(float(r.mass_balance_error(2000.0))) < 1e-12
    expected = {"at_rest": 5.0 / gain, "energy": 5.0 / math.sqrt(gain), "free": 5.0}[reading]
    assert float(r.final.u[0]) == pytest.approx(expected, rel=1e-5)
    if reading == "energy":
        assert (5.0 - expected) / (5.0 - 5.0 / gain) == pytest.approx(0.5, rel=0.01)


def test_erosion_at_rest():
    """A heap held by friction on flat ground: with the thesis's reading (`erosion_at_rest`)
    the bed under it erodes, by the rolling law under the heap's static Coulomb stress, and
    not at all without an erodible layer; by default a held slice erodes nothing. The mass
    balance holds and the eroded volume's derivative w.r.t. the alpha0 mean is finite."""
    def heap(layer_m):
        zones = [(0.0, 400.0, layer_m)] if layer_m else []
        path = jf.FlowPath.from_profile([0.0, 400.0], [0.0, 0.0], cell_size_m=2.0,
                                    erodible_zones=zones)
        return path, jf.uniform_source(path, 100.0, 140.0, 200.0, 8)  # 5 m deep

    def run(path, s0, config, mean_rad=BED.alpha0.mean_rad):
        bed = jf.Bed(BED.grain, jf.Alpha0Distribution(mean_rad, BED.alpha0.sd_rad))
        p = jf.RunoutParams.from_units(basal_friction_deg=30, internal_friction_deg=35,
                                       unit_weight_knm3=20, law=jf.RollingLaw(bed))
        return jf.simulate(path, s0, p, config)

    at_rest = jf.RunoutConfig(erosion_at_rest=True, t_end_s=20.0, n_saves=10)

    def run_and_tangent(path, s0):  # the run and its tangent w.r.t. the alpha0 mean: one
        # program, which the heaps with and without a layer share (their arrays alone differ)
        return jax.jvp(lambda m: run(path, s0, at_rest, m), (BED.alpha0.mean_rad,),
                       (jnp.asarray(1.0),))

    path, s0 = heap(50.0)
    r, d_eroded = run_and_tangent(path, s0)
    d_eroded = d_eroded.final.eroded_m3
    assert bool(r.final.held_all) and float(r.final.eroded_m3) > 1.0
    assert float(r.max_erosion_depth_m) < 50.0  # the layer is not exhausted
    assert abs(float(r.mass_balance_error(1.0))) < 1e-12 and not bool(r.ran_out_of_steps)
    # a larger alpha0 lowers the threshold [3-1]: more erosion, as the thesis's §5.5 found
    assert np.isfinite(float(d_eroded)) and float(d_eroded) > 0
    assert float(run_and_tangent(*heap(0.0))[0].final.eroded_m3) == 0.0
    default = jf.RunoutConfig(t_end_s=20.0, n_saves=10)
    assert float(run(path, s0, default).final.eroded_m3) == 0.0


# --- the boundary-block scheme (docs/model.md §2a) ---------------------------------------------

def _blocks(**kw):
    return jf.RunoutConfig(scheme="blocks", energy_form=False, **kw)


def test_boundary_blocks_hold_a_thin_sheet_at_rest():
    """The sheet of `test_mass_on_gentle_slope_does_not_move`: each end block's push
    P / M = k0 g h / l ~ 0.5 m/s^2 is below the friction margin, so no block moves (the
    blocks' derivatives: `test_boundary_blocks_gradient_matches_central_differences`)."""
    path = incline(10 * DEG, 300.0)
    s0 = jf.uniform_source(path, 50.0, 70.0, 6.0, 8)
    base = params(20.0, phi_deg=35.0)
    cfg = _blocks(t_end_s=5.0, n_saves=20)
    r = jf.simulate(path, s0, base, cfg)
    assert bool(r.stopped) and bool(r.final.held_all) and float(r.runout_distance_m) == 0.0
    np.testing.assert_array_equal(np.asarray(r.final.x), np.asarray(s0.x))
    assert r.u.shape == (20, 9) and _finite(r)


def test_boundary_blocks_spread_a_heap_symmetrically():
    """A symmetric heap on flat ground (12 m high, 40 m wide, flanks ~30 deg, phi_b 15 deg)
    spreads as its mirror image: interfaces
    mirrored about the centre, block velocities opposite."""
    path = jf.FlowPath.from_profile([0.0, 400.0], [0.0, 0.0], cell_size_m=1.0)
    xi = np.linspace(-1, 1, 13)
    s0 = jf.initial_state(path, 200.0 + 20.0 * xi, np.diff(xi - xi**3 / 3) * 240.0)  # 12 m
    r = jf.simulate(path, s0, params(15.0, phi_deg=30.0), _blocks(t_end_s=8.0, n_saves=8))
    x, u = np.asarray(r.x), np.asarray(r.u)
    assert float(r.final.x[-1] - r.final.x[0]) > 44.0  # it spread (creeping at 8 s)
    np.testing.assert_allclose(x[:, ::-1], 400.0 - x, atol=1e-9)
    np.testing.assert_allclose(u[:, ::-1], -u, atol=1e-9)


def test_boundary_blocks_conserve_momentum_while_gaining_mass():
    """One slice (two blocks) gliding frictionless on flat erodible ground at a constant
    rate, entrained mass entering at rest: its own pressure spreads it, but the blocks'
    total momentum sum M U stays m0 u0 while the mass grows (the trench it digs slows it
    by ~1e-6, as in `test_entrained_momentum_readings_on_one_slice`)."""
    path, s0, p = _gliding_slice()
    r = jf.simulate(path, s0, p, _blocks(rheology="coulomb", t_end_s=1.0, n_saves=4))
    gain = float(r.final_volume_m3) / 50.0
    assert gain > 1.003 and abs(float(r.mass_balance_error(2000.0))) < 1e-12
    u = np.asarray(r.final.u)
    assert u[1] > u[0]  # spreading
    momentum = float(np.sum(np.asarray(r.final.volume)) / 2 * (u[0] + u[1]))
    assert momentum == pytest.approx(50.0 * 5.0, rel=1e-5)


NEWTON = {"implicit_newton": 4, "cfl": 0.4}
GRADIENT_SCHEMES = {"blocks": {}, "slices, Newton steps": NEWTON, "blocks, Newton steps": NEWTON,
                    "slices, odd-even correction": {"odd_even_damping": 1.0},
                    "slices, extrapolated ends": {"extrapolated_ends": "both"}}


@pytest.mark.parametrize("scheme,fields", GRADIENT_SCHEMES.items(), ids=GRADIENT_SCHEMES)
def test_gradient_matches_central_differences_on_blocks_and_with_newton_steps(scheme, fields):
    """d(runout, final volume, max front speed) / d(phi_b, xi) of a Voellmy dam break with
    Rankine pressure and entrainment on a curved path, forward mode against central
    differences (float64): on the boundary blocks, with the Newton steps of the
    implicit interslice step (`implicit_newton`, at C = 0.4) on either scheme, and with
    the slices' odd-even correction (`odd_even_damping = 1`), and with both free ends
    extrapolated (`extrapolated_ends = "both"`)."""
    path = jf.FlowPath.from_profile([0.0, 150.0, 300.0], [90.0, 20.0, 10.0], cell_size_m=2.0,
                                erodible_zones=[(40.0, 200.0, 2.0)])
    s0 = jf.uniform_source(path, 10.0, 40.0, 300.0, 10)
    base = params(22.0, xi=400.0, phi_deg=35.0, law=jf.ConstantRate(jnp.asarray(2e-3)))
    cfg = (_blocks(t_end_s=12.0, n_saves=6, **fields) if scheme.startswith("blocks")
           else jf.RunoutConfig(t_end_s=12.0, n_saves=6, **fields))

    def f(z):
        p = eqx.tree_at(lambda q: (q.basal_friction_rad, q.turbulence_ms2), base,
                        (z[0], z[1]))
        return _outputs(jf.simulate(path, s0, p, cfg))

    z0 = jnp.array([22.0 * DEG, 400.0])
    jac = np.asarray(jax.jit(jax.jacfwd(f))(z0))
    fj = jax.jit(f)
    for k, h in enumerate((1e-6, 1e-3)):
        e = jnp.zeros(2).at[k].set(h)
        fd = (np.asarray(fj(z0 + e)) - np.asarray(fj(z0 - e))) / (2 * h)
        np.testing.assert_allclose(jac[:, k], fd, rtol=1e-4, atol=1e-8 * np.abs(fd).max())
    assert np.abs(jac).min() > 0


@pytest.mark.parametrize("build,message", [
    (lambda p: jf.uniform_source(p, 100.0, 50.0, 200.0, 8), "x_end_m must exceed x_start_m"),
    (lambda p: jf.uniform_source(p, 350.0, 500.0, 200.0, 8), r"\[350, 500\] m lie outside"),
    (lambda p: jf.uniform_source(p, 50.0, 100.0, -200.0, 8), "volume_m3 must be > 0"),
    (lambda p: jf.initial_state(p, [10.0, 20.0], [1.0, 2.0]), "one more value"),
    (lambda p: jf.initial_state(p, [10.0, 20.0, 15.0], [1.0, 2.0]),
     r"x_interfaces\[2\] = 15 <= x_interfaces\[1\] = 20"),
    (lambda p: jf.initial_state(p, [10.0, 20.0], [math.nan]), "volumes_m3 must be finite"),
    (lambda p: jf.RunoutConfig(cfl=-1.0), "cfl must be > 0"),
    (lambda p: jf.RunoutConfig(t_end_s=math.nan), "t_end_s must be finite"),
    (lambda p: jf.RunoutConfig(dt_max_s=0.0), "dt_max_s must be > 0"),
])
def test_bad_runout_input_is_refused_by_name(build, message):
    """The Python API's sources and configurations refuse bad values with a ValueError that
    names the argument, as the scenes do; traced values pass (checked where they were
    built)."""
    path = jf.FlowPath.from_profile([0.0, 400.0], [100.0, 0.0], cell_size_m=2.0)
    with pytest.raises(ValueError, match=message):
        build(path)
    volumes = jax.jit(lambda v: jf.uniform_source(path, 50.0, 100.0, v, 4).volume)(200.0)
    np.testing.assert_allclose(volumes, 50.0)


def test_boundary_blocks_refuse_the_energy_form():
    with pytest.raises(ValueError, match="energy_form"):
        jf.RunoutConfig(scheme="blocks")


def test_regularised_hold_creeps_at_its_analytic_speed():
    """`numerics.hold_speed_mps` = u_h (docs/model.md §2 item 5): on a slope theta below the
    friction angle the implicit step's fixed point is the creep speed of the regularised
    law, a_c u / sqrt(u^2 + u_h^2) = g sin(theta), u = u_h r / sqrt(1 - r^2) with
    r = tan(theta) / tan(phi_b); far from rest it is the exact Coulomb step; its derivative
    is the implicit function's (central differences); and B1's energy line still holds."""
    from jaxflow._runout import _regularised_speed

    g, theta, phi, u_h, dt = 9.81, math.radians(20), math.radians(30), 1e-3, 0.05
    decel = dt * g * math.cos(theta) * math.tan(phi)
    v = jnp.zeros(())
    for _ in range(400):
        v = _regularised_speed(v + dt * g * math.sin(theta), decel, u_h)
    r = math.tan(theta) / math.tan(phi)
    assert float(v) == pytest.approx(u_h * r / math.sqrt(1 - r**2), rel=1e-10)
    # away from rest: the exact step, less decel (1 - v / sqrt(v^2 + u_h^2)) ~ 2e-9 here
    assert float(_regularised_speed(jnp.array(5.0), 0.1, u_h)) == pytest.approx(4.9, abs=1e-8)
    for s in (1e-4, 0.05, 0.1, 0.1001, 2.0):  # below, at and above the exact hold's edge
        d = float(jax.grad(_regularised_speed)(jnp.array(s), 0.1, u_h))
        fd = (float(_regularised_speed(jnp.array(s + 1e-7), 0.1, u_h))
              - float(_regularised_speed(jnp.array(s - 1e-7), 0.1, u_h))) / 2e-7
        assert d == pytest.approx(fd, rel=1e-6), s
    errors = jfv.b1_energy_line(hold_speed_mps=u_h)
    assert _worst(errors) <= 3e-3, errors


def test_xla_default_options_compute_what_the_suite_compiles():
    """The suite compiles every program with the CLI's quick options (tests/conftest.py); a
    user's `jax.jit` gets XLA's defaults (optimisation level 2, the fusion emitters), a
    different program. On the small twin scene (rolling law, entrainment) both give its
    runout, final volume, max front speed and max height to rounding."""
    from pathlib import Path

    from jaxflow._xla_flags import QUICK_COMPILE

    s = jf.scene.load(Path(__file__).parent / "data" / "twin_small.toml")
    path, s0, params, cfg = s.path(), s.initial_state(), s.params(), s.config()

    def outputs(p):
        r = jf.simulate(path, s0, p, cfg)
        return jnp.stack([r.runout_distance_m, r.final_volume_m3, r.max_front_velocity_mps,
                          r.max_flow_height_m])

    lowered = jax.jit(outputs).lower(params)
    xla_defaults = lowered.compile({"xla_backend_optimization_level": 2,
                                    "xla_cpu_use_fusion_emitters": True})
    quick = lowered.compile(QUICK_COMPILE)
    assert xla_defaults.as_text() != quick.as_text()
    np.testing.assert_allclose(xla_defaults(params), quick(params), rtol=1e-10)
