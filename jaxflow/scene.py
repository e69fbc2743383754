"""Scenes: one TOML file that says everything about a run (cases/README.md documents it).

One table, :data:`SCHEMA`, names every key with its type, unit, default and meaning; the
loader, the `--set` overrides, the dump and the key documentation all read it. A bad file
raises :class:`SceneError` naming the file, the key and the problem (with a did-you-mean
for unknown keys) before anything is run or written.
"""

from __future__ import annotations

import copy
import csv
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from ._rate import GRAIN_RADIUS
from ._runout import RunoutConfig as _CFG  # the numerical defaults, defined once there
from ._runout import EXTRAPOLATED_ENDS, GRADED_ENDS, graded_fractions


class SceneError(ValueError):
    """A problem with a scene file or an override: file, key and what is wrong."""


@dataclass(frozen=True)
class Key:
    kind: str  # "float", "int", "str", "bool", "floats" (list of numbers), "table" (list of tables)
    default: Any = None  # None: required (or optional when `optional`)
    unit: str = ""
    doc: str = ""
    lo: float | None = None
    hi: float | None = None
    hi_open: bool = False
    lo_open: bool = False
    choices: tuple = ()
    optional: bool = False


REQ = None
SCHEMA: dict[str, dict[str, Key]] = {
    "scene": {
        "name": Key("str", "", doc="identifier"),
        "description": Key("str", "", doc="what the scene is"),
        "provenance": Key("str", "", doc="where every number comes from"),
        "reconstructed_profile": Key("bool", True, doc="the profile is a reconstruction "
                                     "from the thesis's text, not a survey"),
    },
    "profile": {
        "x_m": Key("floats", [], "m", "horizontal coordinates of the profile, strictly "
                   "increasing (or give `csv`)"),
        "z_m": Key("floats", [], "m", "elevations at x_m"),
        "csv": Key("str", "", doc="a CSV beside the scene with columns x_m,z_m (instead of "
                   "x_m/z_m)"),
        "cell_size_m": Key("float", 2.0, "m", "bed cell size", lo=0, lo_open=True),
        "extend_m": Key("float", 0.0, "m", "flat run-out appended after the last point", lo=0),
    },
    "width": {
        "width_m": Key("float", 1.0, "m", "constant channel width", lo=0, lo_open=True),
        "x_m": Key("floats", [], "m", "stations of a variable width (with `widths_m`)"),
        "widths_m": Key("floats", [], "m", "widths at `x_m`; empty: constant `width_m`"),
        "csv": Key("str", "", doc="a CSV beside the scene with columns x_m,width_m (as "
                   "`jaxflow profile --channel` writes; instead of x_m/widths_m)"),
        "fan_width_m": Key("float", 0.0, "m", "observed deposit-fan width for the "
                           "lateral-spreading correction C_LS = W_model / W_fan, eq. [6-7] "
                           "(0: none)", lo=0),
    },
    "source": {
        "x_start_m": Key("float", REQ, "m", "upslope end of the source (horizontal)"),
        "x_end_m": Key("float", REQ, "m", "downslope end of the source"),
        "volume_m3": Key("float", REQ, "m^3", "source volume", lo=0, lo_open=True),
        "n_slices": Key("int", 30, "", "number of slices", lo=1),
        "end_fraction": Key("float", 0.0, "", "share of the volume in each end slice, the "
                            "slices growing geometrically towards the middle (0: equal "
                            "slices); small end slices let the fronts keep up, and "
                            "1/n_slices^2 with numerics.scheme = blocks makes the front "
                            "converge at first order (docs/model.md §2b)", lo=0, hi=1),
        "graded_ends": Key("str", "both", choices=GRADED_ENDS, doc="the ends end_fraction "
                           "grades: both, or the rear (upslope) alone, whose small slices "
                           "resolve the thin tail's erosion at a fraction of both ends' "
                           "steps (docs/model.md §2b)"),
    },
    "material": {
        "unit_weight_knm3": Key("float", REQ, "kN/m^3", "debris unit weight", lo=0,
                                lo_open=True),
        "internal_friction_deg": Key("float", REQ, "deg", "internal friction angle "
                                     "(Rankine earth pressure)", lo=0, hi=90, hi_open=True),
    },
    "basal": {
        "rheology": Key("str", _CFG.rheology, choices=("voellmy", "coulomb"), doc="basal "
                        "resistance"),
        "friction_deg": Key("float", REQ, "deg", "basal friction angle", lo=0, hi=90,
                            hi_open=True),
        "turbulence_ms2": Key("float", 500.0, "m/s^2", "Voellmy turbulence coefficient xi",
                              lo=0, lo_open=True),
    },
    "entrainment": {
        "law": Key("str", "none", choices=("rolling", "dynamic", "static", "growth",
                                           "constant", "none"), doc="entrainment law"),
        "d50_mm": Key("float", 10.0, "mm", "median bed grain size (rolling)", lo=0,
                      lo_open=True),
        "grain_radius": Key("str", "half_d50", choices=tuple(GRAIN_RADIUS),
                            doc="rolling grain radius R: d50 / 2 (Ch. 3, App. A) or d50 "
                            "(Ch. 4, 6, 7: 'd50 is adopted here')"),
        "particle_density_kgm3": Key("float", 2600.0, "kg/m^3", "bed grain density "
                                     "(rolling)", lo=0, lo_open=True),
        "alpha0_mean_deg": Key("float", 20.0, "deg", "mean resting angle alpha0 (rolling)",
                               lo=0, hi=90, hi_open=True),
        "alpha0_sd_rad": Key("float", 0.1, "rad", "sd of alpha0 (rolling; the thesis's 0.1 "
                             "is radians)", lo=0, lo_open=True),
        "pdf": Key("str", "normal", choices=("normal", "uniform"), doc="alpha0 PDF (rolling)"),
        "contact_friction": Key("float", 0.0, "", "grain contact friction mu (rolling); 0: "
                                "pure rolling, no slip", lo=0),
        "inertia": Key("str", "thesis", choices=("thesis", "disk"), doc="grain moment of "
                       "inertia (rolling)"),
        "bulking_ratio": Key("float", 1.0, "", "debris volume per bed volume eroded", lo=0,
                             lo_open=True),
        "bed_friction_deg": Key("float", 30.0, "deg", "bed friction (dynamic, static)", lo=0,
                                hi=90, hi_open=True),
        "cohesion_kpa": Key("float", 0.0, "kPa", "bed cohesion (dynamic, static)", lo=0),
        "growth_rate_per_m": Key("float", 0.0, "1/m", "E of eq. [2-20] (growth)", lo=0),
        "rate_mps": Key("float", 0.0, "m/s", "prescribed rate (constant)", lo=0),
        "zones": Key("table", [], "", "erodible zones: tables with x_start_m, x_end_m, "
                     "thickness_m (below the layer the bed is rigid)"),
    },
    "effects": {
        "curvature": Key("bool", _CFG.curvature, doc="centripetal term in the normal stress"),
        "energy_form": Key("bool", _CFG.energy_form, doc="energy form [5-12] away from rest"),
        "energy_blend_time_s": Key("float", _CFG.energy_time_s, "s", "tau of the energy form's blend "
                                   "speed c^2 = (0.1 m/s)^2 + tau abs(X/m): the term's "
                                   "slope in u stays <= 1/tau", lo=0),
        "earth_pressure": Key("str", _CFG.earth_pressure, choices=("rankine", "savage_hutter",
                                                         "isotropic"), doc="k_a/k_p model"),
        "entrained_momentum": Key("str", _CFG.entrained_momentum,
                                  choices=("at_rest", "free", "energy"),
                                  doc="entrained mass enters at rest (m u conserved), free "
                                  "(u unchanged) or with m u^2 conserved ([5-12] literally)"),
        "flow_depth": Key("str", _CFG.flow_depth, choices=("slope_normal", "horizontal"),
                          doc="depth of a slice: V / (W l) slope-normal, or V / (W dx) "
                          "over its horizontal extent as [5-14] is written"),
        "erosion_at_rest": Key("bool", _CFG.erosion_at_rest,
                               doc="slices at rest erode under their static stress, without "
                               "the taper near rest (the thesis's reading, §5.6.3); a mass "
                               "at rest then keeps eroding until t_end_s"),
    },
    "numerics": {
        "t_end_s": Key("float", _CFG.t_end_s, "s", "simulated time limit", lo=0, lo_open=True),
        "dt_max_s": Key("float", _CFG.dt_max_s, "s", "largest time step (the CFL criterion sets it "
                        "below that while the mass moves)", lo=0, lo_open=True),
        "max_steps": Key("int", _CFG.max_steps, "", "step budget of a run (0: t_end_s / dt_max_s + "
                         "n_saves + 20000); a run that reaches neither t_end_s nor static "
                         "equilibrium within it says so; `jaxflow run` extends it by itself",
                         lo=0),
        "cfl": Key("float", _CFG.cfl, "", "factor C of the slice-crossing time step", lo=0, hi=1,
                   lo_open=True),
        "scheme": Key("str", _CFG.scheme, choices=("slices", "blocks"),
                      doc="where velocities live: on the slices (the thesis's, with its energy "
                      "form) or on DAN's boundary blocks between them (momentum form only: "
                      "set effects.energy_form = false; converges faster, docs/model.md §2a)"),
        "odd_even_damping": Key("float", _CFG.odd_even_damping, "", "beta of the interfaces' "
                                "odd-even correction on the slices (0: off, the thesis's "
                                "scheme; 1 damps the slices' checkerboard in a few steps and "
                                "halves B3's depth error; at most 0.25 / cfl; not with "
                                "numerics.scheme = blocks), docs/model.md §2c", lo=0),
        "hold_speed_mps": Key("float", _CFG.hold_speed_mps, "m/s", "u_h of a regularised "
                              "Coulomb friction, a_c u / sqrt(u^2 + u_h^2) (0: the exact "
                              "hold, a slice held in one step); > 0 makes the step smooth "
                              "in the state, at the price of a creep at ~u_h below the "
                              "friction angle; what it does to a study's smoothness is "
                              "measured in docs/calibration.md (docs/model.md §2 item 5)",
                              lo=0),
        "extrapolated_ends": Key("str", _CFG.extrapolated_ends, choices=EXTRAPOLATED_ENDS,
                                 doc="free ends that move with the slices' velocities "
                                 "extrapolated to them where that stretches the end slice "
                                 "(none: each with its end slice's velocity, the default): "
                                 "the rear halves the eroded volume's error in the number "
                                 "of slices at the same steps; not with numerics.scheme = "
                                 "blocks (docs/model.md §2 item 2)"),
        "implicit_newton": Key("int", _CFG.implicit_newton, "", "Newton steps (with a "
                               "line search) of the implicit interslice step; 0: the linearly "
                               "implicit step alone, whose full step can overshoot through "
                               "the active/passive transition at larger cfl (docs/model.md §2 "
                               "item 6)", lo=0),
        "entrain_every": Key("int", _CFG.entrain_every, "", "steps between updates of the "
                             "entrainment rate, held in between (1: every step). Not the "
                             "thesis's Dt_e, the finite-difference step of [5-8], which "
                             "jaxflow's quadrature does not need", lo=1),
        "end_at_stop": Key("bool", _CFG.end_at_stop, doc="end the run once the mass has "
                           "stopped (held, or quiet for 5 s) rather than at t_end_s: fewer "
                           "steps, but a quiet mass can still creep and erode (the measured "
                           "differences: docs/benchmarks.md); not with effects.erosion_at_rest"),
        "bed_window_cells": Key("int", _CFG.bed_window_cells, "", "smallest window of bed "
                                "cells the erosion bookkeeping and the per-cell peaks work on: "
                                "the smallest of this, 4x, 16x ... or the whole bed that holds "
                                "the mass (0: always the whole bed). The same results; only "
                                "the time changes (docs/benchmarks.md)", lo=0),
        "n_saves": Key("int", _CFG.n_saves, "", "saved states (the coarse time grid)", lo=2),
        "n_alpha": Key("int", 24, "", "alpha0 quadrature nodes (rolling)", lo=2),
        "n_time": Key("int", 8, "", "t(alpha0) quadrature nodes per phase (rolling; 8 leave "
                      "~1e-8 on E, far below the rate table's 1e-3)", lo=2),
        "rate_table": Key("bool", True, doc="tabulate the rolling rate once per run over "
                          "(tau, theta) and interpolate (false: the kernel every slice and step)"),
        "rate_table_per_decade": Key("int", 16, "", "rate-table nodes per decade of drag", lo=2),
        "rate_table_slopes": Key("int", 24, "", "rate-table slope nodes, 0 to the steepest "
                                 "bed slope + 14 deg", lo=2),
    },
    "observations": {
        "runout_distance_m": Key("table", [], "m", "{value, sd}: horizontal travel of the "
                                 "front"),
        "final_volume_m3": Key("table", [], "m^3", "{value, sd}"),
        "max_front_velocity_mps": Key("table", [], "m/s", "{value, sd}"),
        "max_erosion_depth_m": Key("table", [], "m", "{value, sd}"),
        "front_velocity_mps": Key("table", [], "m/s", "stations: {x_m, value, sd}: the "
                                  "front's speed when it first reaches x_m"),
        "erosion_depth_m": Key("table", [], "m", "stations: {x_m, value, sd}: final "
                               "(vertical) erosion depth at x_m"),
    },
    "thesis_results": {},  # free numbers for comparison only (never observations)
    "priors": {},  # dotted free key -> prior text (jaxflow.priors), for `jaxflow posterior`
}
FREE_FORM = ("thesis_results", "priors")  # sections whose keys are not in SCHEMA
OBS_SCALARS = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
               "max_erosion_depth_m")
OBS_STATIONS = ("front_velocity_mps", "erosion_depth_m")


def _suggest(name: str, options) -> str:
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _check_value(where: str, spec: Key, value):
    if spec.kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SceneError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise SceneError(f"{where}: must be finite, got {value!r}")
        if abs(value) > 1e15:  # beyond any landslide: a unit or typing error
            raise SceneError(f"{where}: |value| must be <= 1e15, got {value!r}")
    elif spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(f"{where}: expected an integer, got {value!r}")
    elif spec.kind == "bool":
        if not isinstance(value, bool):
            raise SceneError(f"{where}: expected true or false, got {value!r}")
    elif spec.kind == "str":
        if not isinstance(value, str):
            raise SceneError(f"{where}: expected a string, got {value!r}")
        if spec.choices and value not in spec.choices:
            raise SceneError(f"{where}: must be one of {', '.join(spec.choices)}, got "
                             f"{value!r}{_suggest(value, spec.choices)}")
    elif spec.kind == "floats":
        if not isinstance(value, list) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise SceneError(f"{where}: expected a list of numbers")
        value = [float(v) for v in value]
        if not all(math.isfinite(v) for v in value):
            raise SceneError(f"{where}: must be finite")
    if spec.kind in ("float", "int"):
        unit = f" {spec.unit}" if spec.unit else ""
        if spec.lo is not None and (value < spec.lo or (spec.lo_open and value == spec.lo)):
            op = ">" if spec.lo_open else ">="
            raise SceneError(f"{where}: must be {op} {spec.lo:g}{unit}, got {value!r}")
        if spec.hi is not None and (value > spec.hi or (spec.hi_open and value == spec.hi)):
            op = "<" if spec.hi_open else "<="
            raise SceneError(f"{where}: must be {op} {spec.hi:g}{unit}, got {value!r}")
    return value


def _check_observation(where: str, value, station: bool):
    fields = ("x_m", "value", "sd") if station else ("value", "sd")
    items = value if station else [value]
    if station and not isinstance(value, list):
        raise SceneError(f"{where}: expected a list of {{x_m, value, sd}} tables")
    out = []
    for i, item in enumerate(items):
        w = f"{where}[{i}]" if station else where
        if not isinstance(item, dict):
            raise SceneError(f"{w}: expected a table with {', '.join(fields)}")
        for k in item:
            if k not in fields:
                raise SceneError(f"{w}.{k}: unknown key{_suggest(k, fields)}")
        for k in fields:
            if k not in item:
                raise SceneError(f"{w}: missing key '{k}'")
        clean = {k: _check_value(f"{w}.{k}", Key("float"), item[k]) for k in fields}
        if clean["sd"] <= 0:
            raise SceneError(f"{w}.sd: the uncertainty must be > 0, got {clean['sd']!r}")
        out.append(clean)
    return out if station else out[0]


def validate(raw: dict, source: str = "<scene>", base_dir: Path | None = None) -> dict:
    """Check a parsed scene against :data:`SCHEMA`; return it with defaults filled in."""
    data: dict[str, dict] = {}
    for section in raw:
        if section not in SCHEMA:
            raise SceneError(f"{source}: unknown section [{section}]{_suggest(section, SCHEMA)}")
    for section, keys in SCHEMA.items():
        given = raw.get(section, {})
        if not isinstance(given, dict):
            raise SceneError(f"{source}: [{section}] must be a table")
        if section == "thesis_results":
            data[section] = {k: _check_value(f"{source}: thesis_results.{k}", Key("float"), v)
                             for k, v in given.items()}
            continue
        if section == "priors":
            data[section] = _check_priors(source, given)
            continue
        out = {}
        for k, v in given.items():
            if k not in keys:
                raise SceneError(f"{source}: unknown key {section}.{k}{_suggest(k, keys)}")
        for k, spec in keys.items():
            where = f"{source}: {section}.{k}"
            if k not in given:
                if spec.default is REQ and not spec.optional:
                    raise SceneError(f"{where}: missing (required)")
                out[k] = copy.deepcopy(spec.default)
                continue
            if section == "observations":
                absent = given[k] == []  # the "not observed" default
                out[k] = [] if absent else _check_observation(where, given[k], k in OBS_STATIONS)
            elif spec.kind == "table":
                out[k] = _check_zones(where, given[k])
            else:
                out[k] = _check_value(where, spec, given[k])
        data[section] = out
    if data["numerics"]["scheme"] == "blocks" and data["effects"]["energy_form"]:
        raise SceneError(f"{source}: numerics.scheme = \"blocks\" has no energy form: set "
                         "effects.energy_form = false with it")
    n = data["numerics"]
    if n["odd_even_damping"] > 0 and n["scheme"] == "blocks":
        raise SceneError(f"{source}: numerics.odd_even_damping is for numerics.scheme = "
                         "\"slices\": the boundary blocks have no odd-even mode to damp")
    if n["extrapolated_ends"] != "none" and n["scheme"] == "blocks":
        raise SceneError(f"{source}: numerics.extrapolated_ends is for numerics.scheme = "
                         "\"slices\": the boundary blocks carry the free ends' velocities "
                         "themselves")
    if n["odd_even_damping"] * n["cfl"] > 0.25:
        raise SceneError(f"{source}: numerics.odd_even_damping = {n['odd_even_damping']} with "
                         f"numerics.cfl = {n['cfl']}: at most 0.25 / cfl, "
                         f"{0.25 / n['cfl']:.4g} (docs/model.md §2c)")
    _check_geometry(data, source, base_dir)
    return data


def _check_priors(source, given: dict) -> dict[str, str]:
    """[priors]: `section.key = "normal(20, 3)"` (TOML reads the dotted key as a nested
    table; both forms are taken), each a prior `jaxflow.distributions.parse_distribution` accepts."""
    from .distributions import parse_distribution

    flat = {}
    for k, v in given.items():
        for key, text in ({f"{k}.{kk}": vv for kk, vv in v.items()} if isinstance(v, dict)
                          else {k: v}).items():
            section, _, name = key.partition(".")
            if section not in SCHEMA or section in FREE_FORM or name not in SCHEMA[section]:
                raise SceneError(f"{source}: priors.{key}: not a scene key (give "
                                 "section.key, e.g. basal.friction_deg)")
            if not isinstance(text, str):
                raise SceneError(f"{source}: priors.{key}: expected a string such as "
                                 f"\"normal(20, 3)\", got {text!r}")
            try:
                flat[key] = str(parse_distribution(key, text))
            except ValueError as err:
                raise SceneError(f"{source}: priors.{key}: {err}") from None
    return flat


def _check_zones(where, zones):
    if not isinstance(zones, list):
        raise SceneError(f"{where}: expected a list of tables")
    fields = ("x_start_m", "x_end_m", "thickness_m")
    out = []
    for i, z in enumerate(zones):
        if not isinstance(z, dict):
            raise SceneError(f"{where}[{i}]: expected a table with {', '.join(fields)}")
        for k in z:
            if k not in fields:
                raise SceneError(f"{where}[{i}].{k}: unknown key{_suggest(k, fields)}")
        clean = {}
        for k in fields:
            if k not in z:
                raise SceneError(f"{where}[{i}]: missing key '{k}'")
            clean[k] = _check_value(f"{where}[{i}].{k}", Key("float", lo=0 if k ==
                                                              "thickness_m" else None), z[k])
        if clean["x_end_m"] <= clean["x_start_m"]:
            raise SceneError(f"{where}[{i}]: x_end_m must exceed x_start_m")
        out.append(clean)
    return out


def _columns_from_csv(data, section, columns, source, base_dir):
    """Fill [section]'s `columns` (scene key -> CSV column) from its `csv` key's file."""
    table = data[section]
    if not table["csv"]:
        return
    if any(table[k] for k in columns):
        raise SceneError(f"{source}: {section}: give either csv or {'/'.join(columns)}, "
                         "not both")
    path = (base_dir or Path(".")) / table["csv"]
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        for key, column in columns.items():
            table[key] = [float(r[column]) for r in rows]
    except FileNotFoundError:
        raise SceneError(f"{source}: {section}.csv: no file {path}") from None
    except (KeyError, ValueError, TypeError) as err:
        raise SceneError(f"{source}: {section}.csv {path}: needs numeric columns "
                         f"{','.join(columns.values())} ({err})") from None
    table["csv"] = ""


def _check_geometry(data, source, base_dir):
    _columns_from_csv(data, "profile", {"x_m": "x_m", "z_m": "z_m"}, source, base_dir)
    _columns_from_csv(data, "width", {"x_m": "x_m", "widths_m": "width_m"}, source, base_dir)
    prof = data["profile"]
    x, z = prof["x_m"], prof["z_m"]
    if len(x) < 2 or len(x) != len(z):
        raise SceneError(f"{source}: profile.x_m and profile.z_m must have the same length "
                         f">= 2 (got {len(x)} and {len(z)})")
    if not all(math.isfinite(v) for v in x + z):
        raise SceneError(f"{source}: profile: NaN or infinite value")
    for i in range(1, len(x)):
        if x[i] <= x[i - 1]:
            raise SceneError(f"{source}: profile.x_m must increase strictly: x_m[{i}] = "
                             f"{x[i]:g} <= x_m[{i - 1}] = {x[i - 1]:g}")
    src = data["source"]
    if not src["x_start_m"] < src["x_end_m"]:
        raise SceneError(f"{source}: source.x_end_m must exceed source.x_start_m")
    try:
        graded_fractions(src["n_slices"], src["end_fraction"], src["graded_ends"])
    except ValueError as err:
        raise SceneError(f"{source}: source.{err}") from None
    if src["x_start_m"] < x[0] or src["x_end_m"] > x[-1]:
        raise SceneError(f"{source}: source [{src['x_start_m']:g}, {src['x_end_m']:g}] m lies "
                         f"outside the profile [{x[0]:g}, {x[-1]:g}] m")
    w = data["width"]
    if len(w["x_m"]) != len(w["widths_m"]):
        raise SceneError(f"{source}: width.x_m and width.widths_m must have equal length")
    if any(v <= 0 for v in w["widths_m"]):
        raise SceneError(f"{source}: width.widths_m must be > 0")
    ent = data["entrainment"]
    if ent["law"] == "rolling" and ent["pdf"] == "normal":
        steepest = max(math.degrees(math.atan2(z[i - 1] - z[i], x[i] - x[i - 1]))
                       for i in range(1, len(x)))
        if ent["alpha0_mean_deg"] >= 90 - max(steepest, 0):
            raise SceneError(f"{source}: entrainment.alpha0_mean_deg = "
                             f"{ent['alpha0_mean_deg']:g} lies outside the alpha0 support "
                             f"[0, 90 - slope) on the profile's steepest segment "
                             f"({steepest:.1f} deg)")


def argument_keys(data: dict) -> dict[str, float]:
    """The scene's physical numbers that `Scene.inputs` passes to its stored program as
    arguments, by "section.key": every float of [basal], [material] and [entrainment] but
    `entrainment.contact_friction` (0 there means pure rolling: a choice, not a value)."""
    return {f"{section}.{key}": value for section in ("basal", "material", "entrainment")
            for key, value in data[section].items()
            if type(value) is float and (section, key) != ("entrainment", "contact_friction")}


def _replaced(data: dict, values: dict) -> dict:
    """A copy of scene data with `values` ({"section.key": value}) in place."""
    out = copy.deepcopy(data)
    for name, value in values.items():
        section, key = name.split(".")
        out[section][key] = value
    return out


@dataclass
class Scene:
    """A validated scene: `data` holds every key (defaults filled in)."""

    data: dict
    source: str = "<scene>"
    base_dir: Path = field(default_factory=lambda: Path("."))

    # --- construction ---------------------------------------------------------------------
    def with_overrides(self, assignments: list[str]) -> Scene:
        """A copy with `section.key=value` assignments (value in TOML syntax; bare words
        are strings)."""
        raw = copy.deepcopy(self.data)
        for item in assignments:
            if "=" not in item:
                raise SceneError(f"--set {item!r}: expected section.key=value")
            name, text = item.split("=", 1)
            if "." not in name:
                raise SceneError(f"--set {item!r}: expected section.key=value")
            section, key = name.strip().split(".", 1)
            if section not in SCHEMA:
                raise SceneError(f"--set {name}: unknown section{_suggest(section, SCHEMA)}")
            if section not in FREE_FORM and key not in SCHEMA[section]:
                raise SceneError(f"--set {name}: unknown key{_suggest(key, SCHEMA[section])}")
            try:
                value = tomllib.loads(f"v = {text}")["v"]
            except tomllib.TOMLDecodeError:
                value = text.strip()
            raw.setdefault(section, {})[key] = value
        return Scene(validate(raw, f"{self.source} (with --set)", self.base_dir), self.source,
                     self.base_dir)

    def with_observations(self, observations: dict, source: str) -> Scene:
        """A copy whose observations are replaced by `observations` (the [observations]
        table's keys; `source` names the file in errors)."""
        raw = copy.deepcopy(self.data)
        raw["observations"] = observations
        return Scene(validate(raw, source, self.base_dir), self.source, self.base_dir)

    def without_entrainment(self) -> Scene:
        return self.with_overrides(["entrainment.law='none'"])

    # --- the model objects -------------------------------------------------------------------
    def path(self):
        from ._path import FlowPath

        d = self.data
        w = d["width"]
        width = (w["x_m"], w["widths_m"]) if w["widths_m"] else w["width_m"]
        zones = [(z["x_start_m"], z["x_end_m"], z["thickness_m"])
                 for z in d["entrainment"]["zones"]]
        return FlowPath.from_profile(d["profile"]["x_m"], d["profile"]["z_m"],
                                 cell_size_m=d["profile"]["cell_size_m"], erodible_zones=zones,
                                 width_m=width, extend_m=d["profile"]["extend_m"])

    def initial_state(self, path=None):
        from ._runout import uniform_source

        s = self.data["source"]
        return uniform_source(path if path is not None else self.path(), s["x_start_m"],
                              s["x_end_m"], s["volume_m3"], s["n_slices"], s["end_fraction"],
                              s["graded_ends"])

    def law(self):
        from ._laws import ConstantRate, GrowthLaw, MedinaDynamic, MedinaStatic, RollingLaw
        from ._rate import Bed

        e, n = self.data["entrainment"], self.data["numerics"]
        f = lambda v: jnp.asarray(v, dtype=float)
        if e["law"] == "rolling":
            bed = Bed.from_units(d50_mm=e["d50_mm"], particle_density_kgm3=e[
                "particle_density_kgm3"], alpha0_mean_deg=e["alpha0_mean_deg"],
                alpha0_sd_rad=e["alpha0_sd_rad"], pdf=e["pdf"], inertia=e["inertia"],
                contact_friction=e["contact_friction"] or None, grain_radius=e["grain_radius"])
            table = ((n["rate_table_per_decade"], n["rate_table_slopes"]) if n["rate_table"]
                     else None)
            return RollingLaw(bed, n_alpha=n["n_alpha"], n_time=n["n_time"], table=table)
        if e["law"] == "dynamic":
            return MedinaDynamic(jnp.deg2rad(f(e["bed_friction_deg"])), f(e["cohesion_kpa"] * 1e3))
        if e["law"] == "static":
            return MedinaStatic(jnp.deg2rad(f(e["bed_friction_deg"])), f(e["cohesion_kpa"] * 1e3))
        if e["law"] == "growth":
            return GrowthLaw(f(e["growth_rate_per_m"]))
        if e["law"] == "constant":
            return ConstantRate(f(e["rate_mps"]))
        return None

    def params(self):
        from ._runout import RunoutParams

        d = self.data
        return RunoutParams.from_units(
            basal_friction_deg=d["basal"]["friction_deg"],
            turbulence_ms2=d["basal"]["turbulence_ms2"],
            internal_friction_deg=d["material"]["internal_friction_deg"],
            unit_weight_knm3=d["material"]["unit_weight_knm3"],
            bulking_ratio=d["entrainment"]["bulking_ratio"], law=self.law())

    def inputs(self, prepared: bool = False, store=None):
        """(path, initial state, parameters) of a run, built in one compiled program (op by
        op, each small array operation in them would be compiled on its own, in every
        process); `prepared`: with the entrainment law prepared for the path
        (:func:`jaxflow.prepare`, the rolling law's rate table); `store`, an
        `ExecutableStore` to keep the program in. There the physical numbers
        (`argument_keys`) are the program's arguments and the rest of the data its key, so
        a new value of one of them (`--set basal.friction_deg=...`) reuses the program."""
        build, numbers, key = self._inputs_program(prepared)
        if store is None:
            return build()
        return store.call(build, numbers, key=key)

    def inputs_ahead(self, prepared: bool, store):
        """Where `store` does not hold the program of `inputs(prepared, store)`: start
        compiling it in the background (`ExecutableStore.prepare`) and return the shapes of
        its outputs (`jax.ShapeDtypeStruct`s, traced meanwhile), so that the run's program
        can compile beside it; else None."""
        import equinox as eqx

        build, numbers, key = self._inputs_program(prepared)
        if store.holds(build, numbers, key=key):
            return None
        store.prepare(build, numbers, key=key)
        return eqx.filter_eval_shape(build, numbers)

    def _inputs_program(self, prepared: bool):
        """(the inputs' program, its arguments, the rest of the data as its store key)."""
        import jax

        from ._runout import prepare

        def build(numbers=None):
            scene = self if numbers is None else Scene(  # (validated: self's data)
                _replaced(self.data, numbers), self.source, self.base_dir)
            path = scene.path()
            params = scene.params()
            return path, scene.initial_state(path), prepare(path, params) if prepared else params

        numbers = {k: np.float64(v) for k, v in argument_keys(self.data).items()}
        rest = _replaced(self.data, dict.fromkeys(numbers))
        return jax.jit(build), numbers, (prepared, repr(rest))

    def config(self):
        from ._runout import RunoutConfig

        d, n = self.data, self.data["numerics"]
        return RunoutConfig(
            rheology=d["basal"]["rheology"], earth_pressure=d["effects"]["earth_pressure"],
            curvature=d["effects"]["curvature"], energy_form=d["effects"]["energy_form"],
            energy_time_s=d["effects"]["energy_blend_time_s"],
            entrained_momentum=d["effects"]["entrained_momentum"],
            flow_depth=d["effects"]["flow_depth"], erosion_at_rest=d["effects"]["erosion_at_rest"],
            cfl=n["cfl"], scheme=n["scheme"],
            dt_max_s=n["dt_max_s"], t_end_s=n["t_end_s"], entrain_every=n["entrain_every"],
            max_steps=n["max_steps"], n_saves=n["n_saves"], end_at_stop=n["end_at_stop"],
            bed_window_cells=n["bed_window_cells"], implicit_newton=n["implicit_newton"],
            odd_even_damping=n["odd_even_damping"], hold_speed_mps=n["hold_speed_mps"],
            extrapolated_ends=n["extrapolated_ends"])

    @property
    def bulking_ratio(self) -> float:
        return (self.data["entrainment"]["bulking_ratio"]
                if self.data["entrainment"]["law"] != "none" else 1.0)


def load(path: str | Path) -> Scene:
    """Read and validate a scene file."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise SceneError(f"{p}: no such scene file") from None
    except (IsADirectoryError, PermissionError) as err:
        raise SceneError(f"{p}: cannot read ({err.strerror})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{p}: not valid TOML: {err}") from None
    return Scene(validate(raw, str(p), p.parent), str(p), p.parent)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def dumps(scene: Scene) -> str:
    """The scene as TOML (every key, defaults included): `load(dumps(s))` gives `s` back."""
    lines = []
    for section, values in scene.data.items():
        if not values and section not in FREE_FORM:
            continue
        lines.append(f"[{section}]")
        for k, v in values.items():
            if section == "observations" and v in ([], None):
                continue
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


def key_reference_markdown() -> str:
    """The key-by-key table of cases/README.md, generated from :data:`SCHEMA`."""
    out = ["| key | type | unit | default | meaning |", "| --- | --- | --- | --- | --- |"]
    for section, keys in SCHEMA.items():
        for k, spec in keys.items():
            default = "required" if spec.default is REQ else (
                "—" if spec.default in ([], "") else f"`{spec.default}`")
            choices = f" ({' / '.join(spec.choices)})" if spec.choices else ""
            out.append(f"| `{section}.{k}` | {spec.kind} | {spec.unit} | {default} | "
                       f"{spec.doc}{choices} |")
    out.append("| `thesis_results.*` | float | | — | the thesis's own results, for comparison "
               "only (never used as observations) |")
    out.append("| `priors.SECTION.KEY` | str | | uniform | the prior of a free key for `jaxflow "
               "posterior`: uniform, loguniform, uniform(a,b), loguniform(a,b), normal(mean,sd), "
               "lognormal(median,sd_ln); `--prior` overrides it (docs/calibration.md) |")
    return "\n".join(out)
