"""The analytical benchmarks of docs/verification.md (B1-B4, B6), set up and measured.

Each function builds its case, runs :func:`jaxflow.simulate` with the given numerical
settings (the library defaults unless told) and returns relative errors against the closed
form. `tests/test_runout.py` asserts on them; `benchmarks/runout.py` reports them.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ._grain import GRAVITY as G
from ._laws import ConstantRate
from ._path import FlowPath
from ._runout import (RunoutConfig, RunoutParams, depth_source, graded_fractions, initial_state,
                      share_edges, simulate, slice_velocity)

DEG = math.pi / 180


def _params(friction_deg, *, xi=500.0, phi_deg=30.0, rho=2000.0, bulking=1.0, law=None):
    return RunoutParams(jnp.asarray(friction_deg * DEG), jnp.asarray(xi),
                        jnp.asarray(phi_deg * DEG), jnp.asarray(rho), jnp.asarray(bulking), law)


def incline(theta_rad: float, length_m: float, cell_m: float = 1.0, **kw) -> FlowPath:
    """A uniform incline of slope length `length_m`."""
    return FlowPath.from_profile([0, length_m * math.cos(theta_rad)],
                             [length_m * math.sin(theta_rad), 0], cell_size_m=cell_m, **kw)


def _at(result, t):
    i = int(np.argmin(np.abs(np.asarray(result.t) - t)))
    # float64 hits the grid to ~1e-12 s; float32 accumulates ~1e-5 s of drift in t
    if abs(float(result.t[i]) - t) >= 1e-3:
        raise ValueError(f"the run has no state at the benchmark time {t:g} s: it ended at "
                         f"{float(result.final.t):.4g} s"
                         + (" (it ran out of steps)" if bool(result.ran_out_of_steps) else ""))
    return i


def b1_energy_line(dt_max_s: float = RunoutConfig.dt_max_s,
                   hold_speed_mps: float = 0.0) -> dict:
    """B1: a Coulomb block, 30 deg slope of 100 m then flat, mu = 0.4.

    The block (0.5 m long) starts with its centre 0.25 m down the slope, so the energy line
    gives a horizontal travel of (H - 0.25 sin 30) / mu and a toe speed of
    sqrt(2 g drop (1 - mu cot 30)). `hold_speed_mps`: the regularised hold's u_h
    (`RunoutConfig.hold_speed_mps`; 0, the exact hold)."""
    h_slope, theta, mu, ell = 100.0, 30 * DEG, 0.4, 0.5
    toe = h_slope / math.tan(theta)
    path = FlowPath.from_profile([0, toe, toe + 300], [h_slope, 0, 0], cell_size_m=0.05)
    s0 = initial_state(path, jnp.array([0.0, ell * math.cos(theta)]), jnp.array([ell]))
    cfg = RunoutConfig(rheology="coulomb", curvature=False, t_end_s=30.0, n_saves=30,
                       dt_max_s=dt_max_s, hold_speed_mps=hold_speed_mps)
    r = simulate(path, s0, _params(math.degrees(math.atan(mu))), cfg)
    drop = h_slope - ell / 2 * math.sin(theta)
    v_toe = math.sqrt(2 * G * drop * (1 - mu / math.tan(theta)))
    return {"travel": float(r.runout_distance_m) / (drop / mu) - 1,
            "toe_speed": float(r.max_front_velocity_mps) / v_toe - 1,
            "stopped": bool(r.stopped)}


B2_SPEEDS = {1: 3.172668, 5: 12.830664, 10: 17.064785, 20: 18.047472}


def b2_voellmy_slope(dt_max_s: float = RunoutConfig.dt_max_s) -> dict:
    """B2: a Voellmy block on 30 deg, mu = 0.2, xi = 500, h = 2: v(t) at 1, 5, 10, 20 s."""
    theta, mu, xi, h = 30 * DEG, 0.2, 500.0, 2.0
    path = incline(theta, 1000.0)
    s0 = initial_state(path, jnp.array([1.0, 1.0 + math.cos(theta)]), jnp.array([h]))
    cfg = RunoutConfig(curvature=False, dt_max_s=dt_max_s, t_end_s=20.0, n_saves=40)
    r = simulate(path, s0, _params(math.degrees(math.atan(mu)), xi=xi), cfg)
    return {f"v({t} s)": float(r.u[_at(r, t), 0]) / v - 1 for t, v in B2_SPEEDS.items()}


def b2_voellmy_flat(dt_max_s: float = RunoutConfig.dt_max_s) -> dict:
    """B2: the same block decelerating on the flat from 20 m/s: stopping distance and time."""
    mu, xi, h = 0.2, 500.0, 2.0
    path = FlowPath.from_profile([0, 500], [0, 0], cell_size_m=1.0)
    s0 = initial_state(path, jnp.array([1.0, 2.0]), jnp.array([h]), 20.0)
    cfg = RunoutConfig(curvature=False, dt_max_s=dt_max_s, t_end_s=10.0, n_saves=100)
    r = simulate(path, s0, _params(math.degrees(math.atan(mu)), xi=xi), cfg)
    return {"stop_distance": float(r.runout_distance_m) / 55.994510 - 1,
            "stop_time": float(r.duration_s) / 6.885941 - 1, "stopped": bool(r.stopped)}


def b6_mass_gain(dt_max_s: float = RunoutConfig.dt_max_s) -> dict:
    """B6: a block on 30 deg (mu = 0.3, m0 = 1000 kg) gaining q = 50 kg/s at rest.

    A bulking ratio of 1000 makes the bed's own lowering negligible (the slice would
    otherwise ride in its own scour, which the rigid-block solution ignores)."""
    theta, mu, rho, q, m0, bulking = 30 * DEG, 0.3, 2000.0, 50.0, 1000.0, 1000.0
    path = incline(theta, 2000.0, erodible_zones=[(0, 2000, 5.0)])
    s0 = initial_state(path, jnp.array([1.0, 1.0 + math.cos(theta)]), jnp.array([m0 / rho]))
    law = ConstantRate(jnp.asarray(q / (rho * bulking)))
    cfg = RunoutConfig(rheology="coulomb", curvature=False, energy_form=False,
                       dt_max_s=dt_max_s, t_end_s=20.0, n_saves=40)
    r = simulate(path, s0, _params(math.degrees(math.atan(mu)), rho=rho, bulking=bulking,
                                   law=law), cfg)
    a = G * (math.sin(theta) - mu * math.cos(theta))
    out = {}
    for t, v in {5: 10.603293, 10: 19.635727, 20: 35.344309}.items():
        i = _at(r, t)
        out[f"v({t} s)"] = float(r.u[i, 0]) / v - 1
        out[f"mass({t} s)"] = float(rho * r.volume[i, 0]) / (m0 + q * t) - 1
        out[f"slower_than_no_gain({t} s)"] = float(r.u[i, 0]) < a * t
    out["mass_balance"] = float(r.mass_balance_error(bulking))
    return out


HYDROSTATIC = RunoutConfig(rheology="coulomb", earth_pressure="isotropic", curvature=False,
                           energy_form=False, t_end_s=10.0, n_saves=20)


def _l1(result, t, theta, s_origin, exact, lo, hi):
    i = _at(result, t)
    x = np.asarray(result.x[i])
    sc = (x[1:] + x[:-1]) / 2 / math.cos(theta) - s_origin
    grid = np.linspace(lo, hi, 4000)
    hn = np.interp(grid, sc, np.asarray(result.height[i]), left=0, right=0)
    he = exact(grid)
    return float(np.trapezoid(np.abs(hn - he), grid) / np.trapezoid(he, grid))


def _zigzag(result, config, t, theta, s_origin, lo, hi):
    """The odd-even (checkerboard) part of depth and velocity among the slices whose
    centres lie in (lo, hi): max |v_i - (v_{i-1} + v_{i+1}) / 2| (a smooth profile's is
    ~ v'' dx^2 / 2)."""
    i = _at(result, t)
    x = np.asarray(result.x[i])
    sc = (x[1:] + x[:-1]) / 2 / math.cos(theta) - s_origin
    inside = ((sc > lo) & (sc < hi))[1:-1]
    odd = lambda v: np.max(np.abs(v[1:-1] - (v[2:] + v[:-2]) / 2)[inside], initial=0.0)
    u = np.asarray(slice_velocity(config, result.u[i]))
    return float(odd(np.asarray(result.height[i]))), float(odd(u))


def _cut_exact(share, x_a, x_b, h0, reservoir, wedge, exact) -> float:
    """The L1 floor of slices holding `share` of the reservoir (front last): the exact
    solution cut into slices of those masses, each at its exact place with its mean
    depth, measured as `_l1` measures a run (`exact`, x_A, x_B and `wedge` are those of
    one time). In the fan the mass ahead of x is (x_B - x)^3 / (3 wedge), with
    h = (x_B - x)^2 / wedge; behind x_A the depth is h0."""
    ahead = reservoir * h0 * np.concatenate([[0.0], np.cumsum(share[::-1])])
    fan = (x_b - x_a) ** 3 / (3 * wedge)
    edges = np.where(ahead <= fan, x_b - np.cbrt(3 * wedge * np.minimum(ahead, fan)),
                     x_a - (ahead - fan) / h0)[::-1]
    centres, depth = (edges[1:] + edges[:-1]) / 2, share * reservoir * h0 / np.diff(edges)
    grid = np.linspace(x_a, x_b, 4000)
    hn, he = np.interp(grid, centres, depth, left=0, right=0), exact(grid)
    return float(np.trapezoid(np.abs(hn - he), grid) / np.trapezoid(he, grid))


def b3_dam_break(n_slices: int = 200, config: RunoutConfig = HYDROSTATIC,
                 end_fraction: float = 0.0, theta_deg: float = 22.0,
                 delta_deg: float = 21.0) -> dict:
    """B3: Mangeney et al. (2000) dam break on `theta_deg` (22), delta = `delta_deg` (21),
    h0 = 1 m, k = 1 (the 30/20 deg variant: theta_deg=30, delta_deg=20).

    At t = 5 and 10 s: the L1 error of h over [x_A, x_B] (slope coordinates, dam at 0);
    its floor, the L1 of the exact solution cut into the run's slices (`_cut_exact`), and
    the same for equal slices ("uniform floor"); the front's error as a fraction of its
    exact travel x_B; and at 5 s the odd-even part of depth (m) and velocity (m/s) in the
    fan (`_zigzag`); the steps the run took. The 80 m reservoir keeps the rarefaction from
    its free back end behind x_A until 10 s. `end_fraction`: the reservoir's slices graded
    as `graded_fractions` (0: equal)."""
    theta, delta, h0 = theta_deg * DEG, delta_deg * DEG, 1.0
    m = G * (math.sin(theta) - math.cos(theta) * math.tan(delta))
    c0 = math.sqrt(G * h0 * math.cos(theta))
    path = incline(theta, 400.0, cell_m=0.5)
    s_dam, reservoir = 100.0, 80.0
    share = graded_fractions(n_slices, end_fraction)
    s_if = s_dam - reservoir + reservoir * share_edges(share)
    r = simulate(path, depth_source(path, s_if * math.cos(theta), np.full(n_slices, h0)),
                 _params(delta_deg), config)
    out = {}
    for t in (5.0, 10.0):
        x_a, x_b = 0.5 * m * t * t - c0 * t, 0.5 * m * t * t + 2 * c0 * t
        wedge = 9 * G * math.cos(theta) * t * t  # in the fan h = (x_B - x)^2 / wedge

        def exact(x, x_a=x_a, x_b=x_b, wedge=wedge):
            return np.where(x <= x_a, h0, np.where(x < x_b, (x_b - x) ** 2 / wedge, 0.0))

        out[f"L1({t:g} s)"] = _l1(r, t, theta, s_dam, exact, x_a, x_b)
        cut = lambda w: _cut_exact(w, x_a, x_b, h0, reservoir, wedge, exact)
        out[f"floor({t:g} s)"] = cut(share)
        out[f"uniform floor({t:g} s)"] = cut(graded_fractions(n_slices))
        front = float(r.x[_at(r, t), -1]) / math.cos(theta) - s_dam
        out[f"front({t:g} s)"] = (front - x_b) / x_b
        if t == 5.0:
            out["zigzag_h(5 s)"], out["zigzag_u(5 s)"] = _zigzag(r, config, t, theta, s_dam, x_a, x_b)
    out["steps"] = int(r.steps_taken)
    return out


B4_REF = {5.0: (89.659087, 3.569075, 23.494897), 10.0: (115.157073, 2.778813, 93.979587)}


def b4_parabolic_cap(n_slices: int = 200, config: RunoutConfig = HYDROSTATIC) -> dict:
    """B4: the Savage-Hutter similarity solution on 35 deg, delta = 25 deg, k = 1,
    L0 = 80 m, V = 426.6667 m^2: L1 error of h over the cap at t = 5 and 10 s."""
    theta, length0, vol = 35 * DEG, 80.0, 426.6667
    hc0 = 3 * vol / (4 * length0)
    path = incline(theta, 800.0, cell_m=0.5)
    s_c = 200.0
    xi = np.linspace(-1, 1, n_slices + 1)
    cumulative = hc0 * length0 * (xi - xi**3 / 3)
    s0 = initial_state(path, (s_c + length0 * xi) * math.cos(theta), np.diff(cumulative))
    r = simulate(path, s0, _params(25.0), config)
    out = {}
    for t, (length, hc, xc) in B4_REF.items():
        exact = lambda x, hc=hc, xc=xc, length=length: hc * np.clip(
            1 - ((x - xc) / length) ** 2, 0, None)
        out[f"L1({t:g} s)"] = _l1(r, t, theta, s_c, exact, xc - length, xc + length)
    return out
