"""The hard-case catalogue (docs/hard_cases.md): kernel and runout edges, float32 against
float64, property-based runs, and a fuzz of the scene parser and the CLI."""

import json
import math
import os
import random
import subprocess
import sys
import tomllib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import jaxflow as jf
from jaxflow import scene as sc
from jaxflow.cli import main

DEG = math.pi / 180
ROOT = Path(__file__).parent.parent
FLUME = jf.Bed.from_units(d50_mm=4, particle_density_kgm3=2700, alpha0_mean_deg=25,
                          alpha0_sd_rad=0.1)


def _finite(*xs):
    return all(bool(jnp.all(jnp.isfinite(jnp.asarray(x)))) for x in xs)


# --- kernel --------------------------------------------------------------------------------

@eqx.filter_jit
def _time_and_grad(grain, drag, theta, a0):
    def t(d):
        v = jf.rolling_time(grain, d, theta, a0)
        return jnp.where(jnp.isfinite(v), v, 0.0)
    return jf.rolling_time(grain, drag, theta, a0), jax.grad(t)(drag)


@pytest.mark.parametrize("friction", [None, 0.7])
def test_drag_exactly_at_and_just_above_threshold(friction):
    b = jf.Bed.from_units(d50_mm=4, particle_density_kgm3=2700, alpha0_mean_deg=25,
                          alpha0_sd_rad=0.1, contact_friction=friction)
    a0, theta = jnp.asarray(10 * DEG), jnp.asarray(31 * DEG)
    t_r = jf.rolling_threshold(b.grain, theta, a0)
    t_at, g_at = _time_and_grad(b.grain, t_r, theta, a0)
    t_up, g_up = _time_and_grad(b.grain, t_r * (1 + 1e-12), theta, a0)
    assert np.isinf(float(t_at)) and float(g_at) == 0.0
    assert np.isfinite(float(t_up)) and float(t_up) > 10.0 and np.isfinite(float(g_up))


_rate_grad = eqx.filter_jit(jax.value_and_grad(
    lambda b, tau, th, m, s: jf.rolling_rate_from_stress(
        jf.Bed(b.grain, jf.Alpha0Distribution(m, s, b.alpha0.kind)), tau, th),
    argnums=(1, 2, 3, 4)))


@pytest.mark.parametrize("theta_deg,mean_deg", [(0.0, 25.0), (1e-6 / DEG, 25.0), (89.0, 0.5),
                                                (31.0, 0.0), (31.0, 59.0)])
def test_rate_finite_at_slope_and_mean_edges(theta_deg, mean_deg):
    args = [jnp.asarray(v) for v in (4081.0, theta_deg * DEG, mean_deg * DEG, 0.1)]
    v, g = _rate_grad(FLUME, *args)
    assert _finite(v, *g) and float(v) > 0


@pytest.mark.parametrize("d50_mm", [0.1, 1.0, 50.0, 300.0, 3000.0])
def test_rate_finite_over_grain_sizes(d50_mm):
    b = jf.Bed.from_units(d50_mm=d50_mm, particle_density_kgm3=2700, alpha0_mean_deg=25,
                          alpha0_sd_rad=0.1)
    for tau in (1.0, 4081.0, 1e6):
        v, g = _rate_grad(b, *[jnp.asarray(x) for x in (tau, 0.5, 25 * DEG, 0.1)])
        assert _finite(v, *g) and float(v) >= 0


# --- runout ----------------------------------------------------------------------------------

@pytest.mark.parametrize("xi", [1.0, 1e6])
def test_extreme_turbulence(xi):
    path = jf.FlowPath.from_profile([0, 200, 1500], [150, 0, 0], cell_size_m=2.0,
                                erodible_zones=[(0, 1500, 2.0)], width_m=10.0)
    s0 = jf.uniform_source(path, 10.0, 60.0, 2000.0, 10)
    p = jf.RunoutParams.from_units(basal_friction_deg=25, turbulence_ms2=xi,
                                   internal_friction_deg=35, unit_weight_knm3=20,
                                   bulking_ratio=1.2, law=jf.RollingLaw(FLUME))
    r = jf.simulate(path, s0, p, jf.RunoutConfig(t_end_s=100.0, n_saves=200))
    assert _finite(r.x, r.u, r.volume, r.height, r.rate)
    assert abs(float(r.mass_balance_error(1.2))) < 1e-9
    assert float(r.runout_distance_m) > 0


def test_near_vertical_drop_onto_flat():
    """A 200 m, 85 deg drop onto flat ground: finite, stops, runs out. (The Voellmy drag of
    the thin falling sheet and, at the corner, the curvature term take most of the energy:
    75 m of runout with curvature, 115 m without - docs/hard_cases.md.)"""
    path = jf.FlowPath.from_profile([0, 40, 40 + 200 / math.tan(85 * DEG), 1200], [200, 200, 0, 0],
                                cell_size_m=1.0)
    s0 = jf.uniform_source(path, 5.0, 39.0, 500.0, 10)
    p = jf.RunoutParams.from_units(basal_friction_deg=20, turbulence_ms2=500,
                                   internal_friction_deg=30, unit_weight_knm3=20)
    r = jf.simulate(path, s0, p, jf.RunoutConfig(t_end_s=120.0, n_saves=240))
    assert _finite(r.x, r.u, r.height)
    assert bool(r.stopped) and float(r.runout_distance_m) > 20.0


# --- property-based ---------------------------------------------------------------------------

PROP_PATH = jf.FlowPath.from_profile([0, 150, 300, 900], [150, 50, 10, 0], cell_size_m=3.0,
                                 erodible_zones=[(60, 500, 1.0)], width_m=8.0)
PROP_CFG = jf.RunoutConfig(t_end_s=400.0, n_saves=400)
PROP_LAW = jf.RollingLaw(jf.Bed.from_units(d50_mm=50, particle_density_kgm3=2600,
                                           alpha0_mean_deg=23, alpha0_sd_rad=0.1))


def _prop_run(friction_deg, xi, phi_deg, volume, entrain):
    s0 = jf.uniform_source(PROP_PATH, 10.0, 40.0, volume, 8)
    p = jf.RunoutParams.from_units(basal_friction_deg=friction_deg, turbulence_ms2=xi,
                                   internal_friction_deg=phi_deg, unit_weight_knm3=20,
                                   bulking_ratio=1.2, law=PROP_LAW if entrain else None)
    return jf.simulate(PROP_PATH, s0, p, PROP_CFG)


def test_crossed_slices_never_raise_the_bed_and_are_flagged():
    """Interfaces that cross (docs/hard_cases.md: Yigong with the slices' energy form at
    240 slices) give the erosion bookkeeping negative demands. They are clipped, so the bed
    only ever lowers, and the run says `slices_crossed`, with a warning in its summary."""
    from jaxflow import outputs
    from jaxflow._runout import _erode

    x = jnp.array([100.0, 110.0, 104.0, 120.0])  # the middle slice has negative length
    _, z = _erode(PROP_PATH, PROP_CFG, PROP_PATH.z0, x, x, jnp.full(3, 0.5))
    assert bool(jnp.all(z <= PROP_PATH.z0)) and bool(jnp.all(z >= PROP_PATH.z_rigid))
    assert float(jnp.min(z - PROP_PATH.z0)) < 0.0  # the slices that do not cross still erode

    r = _prop_run(20.0, 500.0, 30.0, 500.0, True)
    assert not bool(r.slices_crossed)
    saved = np.array(r.x)
    saved[-1, 2] = saved[-1, 3] + 1.0
    crossed = eqx.tree_at(lambda res: res.x, r, saved)
    assert bool(crossed.slices_crossed)
    scene = sc.load(ROOT / "tests" / "data" / "twin_small.toml")
    ok, bad = outputs.summary(scene, r), outputs.summary(scene, crossed)
    assert not ok["slices_crossed"] and not any("crossed" in w for w in ok["warnings"])
    assert bad["slices_crossed"] and any("interfaces crossed" in w for w in bad["warnings"])


def test_odd_even_correction_keeps_yigong_on_240_slices_from_crossing():
    """Yigong on 240 slices with the slices' energy form: without the correction two
    interfaces cross at 41.6 s (docs/hard_cases.md). With `odd_even_damping = 1`, its shift
    saturated below the slower neighbour's wave speed (docs/model.md §2c), the run reaches
    its end with no interface crossed, finite values and the mass balanced."""
    scene = sc.load(ROOT / "cases" / "yigong_2000.toml").with_overrides(
        ["source.n_slices=240", "numerics.odd_even_damping=1", "numerics.max_steps=60000"])
    r = jf.simulate(scene.path(), scene.initial_state(), scene.params(), scene.config())
    assert not bool(r.slices_crossed) and not bool(r.ran_out_of_steps)
    assert float(r.final.t) == scene.config().t_end_s
    assert _finite(r.x, r.u, r.volume, r.height, r.rate)
    assert abs(float(r.mass_balance_error(scene.bulking_ratio))) < 1e-9


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(friction=st.floats(12.0, 30.0), xi=st.floats(100.0, 2000.0), phi=st.floats(20.0, 40.0),
       volume=st.floats(50.0, 3000.0), entrain=st.booleans())
@example(friction=14.0, xi=100.0, phi=20.0, volume=50.0, entrain=False)  # the creeping one
def test_property_runs_stop_conserve_and_stay_finite(friction, xi, phi, volume, entrain):
    r = _prop_run(friction, xi, phi, volume, entrain)
    assert _finite(r.x, r.u, r.volume, r.height, r.rate, r.runout_distance_m)
    # Below the 14.9 deg of the profile's middle segment a mass that comes to rest across
    # its foot sits partly on a slope steeper than its friction and can keep creeping
    # (friction 14 deg, xi 100, 50 m3: rear slices at ~0.35 m/s after 400 s, kinetic energy
    # 1.2 % of its peak; docs/hard_cases.md): only above it must every run stop.
    if friction > 15.0:
        assert bool(r.stopped)
    assert abs(float(r.mass_balance_error(1.2 if entrain else 1.0))) < 1e-9
    assert np.all(np.diff(np.asarray(r.x), axis=1) > 0)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(friction=st.floats(12.0, 27.0), xi=st.floats(100.0, 2000.0), volume=st.floats(50.0, 3000.0),
       entrain=st.booleans())
def test_property_runout_does_not_grow_with_basal_friction(friction, xi, volume, entrain):
    low = float(_prop_run(friction, xi, 30.0, volume, entrain).runout_distance_m)
    high = float(_prop_run(friction + 3.0, xi, 30.0, volume, entrain).runout_distance_m)
    assert high <= low + 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("earth_pressure", ["rankine", "isotropic"])
def test_yigong_jacobian_is_finite(earth_pressure):
    """Yigong's residual Jacobian was 1e116-1e176 (NaN with isotropic earth pressure) while the
    energy form's near-rest term was stiff (docs/hard_cases.md, "The energy form near rest");
    the tangent blew up between t = 114 and 132 s, so 150 s of the run show it."""
    import calibrate as cal

    scene = sc.load(ROOT / "cases" / "yigong_2000.toml").with_overrides(
        ["numerics.t_end_s=150.0", f"effects.earth_pressure='{earth_pressure}'"])
    problem = cal.Problem(scene)
    p = problem.p_scene
    jac = problem.jacobian_p(p)[1] * p  # d r / d ln p
    assert _finite(jac) and np.max(np.abs(jac)) < 100
    if earth_pressure == "rankine":  # the runout row against central differences
        # (the residuals from the same compiled program: its primal output)
        runout = lambda q: problem.jacobian_p(q)[0][0]
        i, rel = 1, 1e-3  # basal friction
        step = np.eye(len(p))[i] * rel
        fd = (runout(p * (1 + step)) - runout(p * (1 - step))) / (2 * rel)
        np.testing.assert_allclose(jac[0, i], fd, rtol=0.02)


# --- float32 against float64 -------------------------------------------------------------------

@pytest.mark.slow
def test_float32_against_float64():
    """Where float32 holds and where it breaks (docs/hard_cases.md)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import precision

    f64 = precision.main(full=False)  # in this (float64) process
    env = {**os.environ, "JAX_ENABLE_X64": "0"}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "precision.py"), "--quick"],
                         capture_output=True, text=True, env=env, check=True)
    f32 = json.loads(out.stdout)
    assert f64["x64"] and not f32["x64"]
    rel = lambda a, b: abs(a / b - 1)
    # Holds in float32: the quadrature kernel, its gradient, the runout figures.
    assert rel(f32["flume_rate_quadrature"], f64["flume_rate_quadrature"]) < 1e-5
    assert rel(f32["flume_rate_dmean"], f64["flume_rate_dmean"]) < 1e-4
    assert rel(f32["time_just_above_threshold"], f64["time_just_above_threshold"]) < 1e-3
    for k in ("runout_m", "max_front_velocity_mps"):
        assert rel(f32["cliff_run"][k], f64["cliff_run"][k]) < 1e-3
    # the entrained volume is looser (7.3e-3 measured with the rate table; docs/hard_cases.md)
    assert rel(f32["cliff_run"]["final_volume_m3"], f64["cliff_run"]["final_volume_m3"]) < 1.5e-2
    assert f32["cliff_run"]["finite"] and f32["cliff_run"]["stopped"]
    assert abs(f32["B1"]["travel"]) < 1e-3 and max(map(abs, f32["B2_slope"].values())) < 1e-3
    # Breaks in float32 (documented): the 1e-9 mass balance, and a negligible rate underflows.
    assert abs(f64["cliff_run"]["mass_balance_error"]) < 1e-12
    # (measured 1.9e-4: docs/hard_cases.md)
    assert 1e-9 < abs(f32["cliff_run"]["mass_balance_error"]) < 1e-3
    assert f64["rate_d50_3000mm_4kPa"] > 0 and f32["rate_d50_3000mm_4kPa"] == 0.0


# --- fuzz of the scene parser and the CLI ---------------------------------------------------------

SCENES = sorted((ROOT / "cases").glob("*.toml"))
JUNK = [None, "", "abc", -1, 0, 1e308, float("nan"), float("inf"), True, [1, 2], {"a": 1}, 1.5]


def _mutations(seed, n):
    rng = random.Random(seed)
    for _ in range(n):
        path = rng.choice(SCENES)
        raw = tomllib.loads(path.read_text())
        section = rng.choice(list(raw))
        kind = rng.choice(["delete", "junk", "rename", "drop_section", "new_key"])
        if kind == "drop_section":
            del raw[section]
        elif kind == "new_key":
            raw[section]["unexpected_key"] = 1.0
        elif raw[section]:
            key = rng.choice(list(raw[section]))
            if kind == "delete":
                del raw[section][key]
            elif kind == "rename":
                raw[section][key + "x"] = raw[section].pop(key)
            else:
                value = rng.choice(JUNK)
                if value is None:
                    del raw[section][key]
                else:
                    raw[section][key] = value
        yield path, raw


def _toml(raw):
    """A crude TOML writer that can also write the junk (nan, inf, nested tables)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if math.isinf(v) else repr(v))
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        raise TypeError(v)
    return "\n".join(f"[{s}]\n" + "\n".join(f"{k} = {val(v)}" for k, v in t.items()) + "\n"
                     for s, t in raw.items() if isinstance(t, dict))


def test_fuzz_scene_parser_and_cli(tmp_path, capsys):
    ran = 0
    for i, (origin, raw) in enumerate(_mutations(seed=7, n=60)):
        f = tmp_path / f"m{i}.toml"
        f.write_text(_toml(raw))
        try:
            sc.load(f)
            ok = True
        except sc.SceneError as err:
            ok = False
            assert str(f) in str(err)
        if not ok:
            out = tmp_path / f"out{i}"
            assert main(["run", str(f), "--out", str(out)]) == 2
            err = capsys.readouterr().err
            assert "error" in err and "Traceback" not in err
            assert not out.exists()
        elif origin.stem == "usgs_flume_2009" and ran < 2:
            out = tmp_path / f"out{i}"
            code = main(["run", str(f), "--out", str(out), "--set", "numerics.t_end_s=1.0"])
            assert code == 0 and (out / "summary.json").exists()
            ran += 1
