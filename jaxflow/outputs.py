"""What a run writes: `summary.json`, `timeseries.csv`, `profile.csv`, `states.npz` and the
thesis's figure set (the files and their columns: cases/README.md, "What a run writes").

Everything is written to a temporary folder first and moved into place at the end, so a
failure leaves nothing partial in the output folder.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._compiled import quick_jit
from ._drawing import draw, subplots  # noqa: F401 - subplots: for calibrate's report
from ._path import bed_elevation
from .scene import OBS_SCALARS, OBS_STATIONS, SCHEMA, Scene, dumps

SUMMARY_KEYS = ("runout_distance_m", "max_front_velocity_mps", "final_volume_m3",
                "initial_volume_m3", "entrained_volume_m3", "max_entrainment_rate_mps",
                "max_erosion_depth_m", "max_flow_height_m", "max_deposit_thickness_m",
                "duration_s", "stopped",
                "mass_balance_error")


@quick_jit
def _numbers(result, bulking_ratio: float, velocity_stations: tuple, depth_stations: tuple):
    """Every figure of the summary in one compiled program (one by one, each small
    operation would be dispatched, and compiled, on its own)."""
    d = {k: getattr(result, k) for k in SUMMARY_KEYS if k != "mass_balance_error"}
    d["mass_balance_error"] = result.mass_balance_error(bulking_ratio)
    d["reached_end_of_profile"] = result.reached_end
    d["min_dt_s"] = result.final.min_dt
    # dt * lambda_k: how stiff the interslice coupling the step treats implicitly was
    d["max_stiffness"] = result.final.max_stiffness
    d["steps_taken"] = result.steps_taken
    d["cfl_efficiency"] = result.cfl_efficiency
    d["ran_out_of_steps"] = result.ran_out_of_steps
    d["slices_crossed"] = result.slices_crossed
    d["simulated_time_s"] = result.final.t
    d["front_velocity_mps"] = [result.front_speed_at(x) for x in velocity_stations]
    d["erosion_depth_m"] = [jnp.interp(x, result.path.x_centres, result.erosion_depth_m)
                            for x in depth_stations]
    return d


def summary(scene: Scene, result, wall_s: float | None = None) -> dict:
    """The run's figures, each observation beside its simulated value, and the thesis's
    own results for comparison."""
    stations = {name: tuple(st["x_m"] for st in scene.data["observations"][name])
                for name in OBS_STATIONS}
    numbers = jax.device_get(_numbers(result, float(scene.bulking_ratio),
                                      stations["front_velocity_mps"], stations["erosion_depth_m"]))
    flags = ("stopped", "reached_end_of_profile", "ran_out_of_steps", "slices_crossed")
    out = {k: (bool(v) if k in flags else int(v) if k == "steps_taken" else float(v))
           for k, v in numbers.items() if k not in OBS_STATIONS}
    out["warnings"] = []
    if out["ran_out_of_steps"]:
        out["warnings"].append(
            f"numerics: the step budget ran out at t = {out['simulated_time_s']:.4g} s, before "
            f"t_end_s and before the mass came to rest ({out['steps_taken']} steps, smallest "
            f"{out['min_dt_s']:.3g} s): the outputs are those of an unfinished run; raise "
            "numerics.max_steps")
    if out["slices_crossed"]:
        out["warnings"].append(
            "numerics: two slice interfaces crossed during the run (a slice of no or negative "
            "length): its depths, pressures and erosion are void, and so are its outputs. "
            "Run it with fewer slices or with numerics.scheme = \"blocks\" (docs/hard_cases.md)")
    fan = scene.data["width"]["fan_width_m"]
    if fan > 0:
        w = scene.data["width"]
        w_model = w["widths_m"][-1] if w["widths_m"] else w["width_m"]
        c_ls = w_model / fan  # eq. [6-7]
        out["lateral_spreading_correction"] = c_ls
        out["max_flow_height_corrected_m"] = out["max_flow_height_m"] * c_ls
        out["max_deposit_thickness_corrected_m"] = out["max_deposit_thickness_m"] * c_ls
    obs = {}
    for name in OBS_SCALARS:
        o = scene.data["observations"][name]
        if o:
            obs[name] = {"observed": o["value"], "sd": o["sd"], "simulated": out[name]}
    for name in OBS_STATIONS:
        for st, v in zip(scene.data["observations"][name], numbers[name], strict=True):
            obs[f"{name}@x={st['x_m']:g}"] = {"observed": st["value"], "sd": st["sd"],
                                             "simulated": float(v)}
    out["observations"] = obs
    out["thesis_results"] = dict(scene.data["thesis_results"])
    out["scene"] = scene.data["scene"]["name"]
    out["scene_sha256"] = scene_hash(scene)
    out["changed_from_defaults"] = changed_from_defaults(scene)
    out["reconstructed_profile"] = scene.data["scene"]["reconstructed_profile"]
    if wall_s is not None:
        out["wall_time_s"] = wall_s
    return out


def scene_hash(scene: Scene) -> str:
    """SHA-256 of the scene as run (its canonical TOML, every key with its value): two runs
    with the same hash ran the same scene."""
    return hashlib.sha256(dumps(scene).encode()).hexdigest()


def changed_from_defaults(scene: Scene) -> dict:
    """Each key with a default that the scene sets otherwise: {"section.key": {"value",
    "default"}}. Keys without a real default (required ones, and those whose default is
    empty: names, the profile's points, zones, observations) are not listed."""
    out = {}
    for section, keys in SCHEMA.items():
        for name, key in keys.items():
            value = scene.data.get(section, {}).get(name, key.default)
            if key.default not in (None, "", []) and value != key.default:
                out[f"{section}.{name}"] = {"value": value, "default": key.default}
    return out


PROFILE_COLUMNS = {
    "x_m": "bed cell centre (horizontal)",
    "z_initial_m": "initial bed elevation",
    "z_final_m": "final bed elevation",
    "erosion_depth_m": "vertical erosion depth, z_initial - z_final",
    "deposit_thickness_m": "slope-normal depth of the final slice above the cell (0: none)",
    "peak_flow_height_m": "largest slope-normal flow depth above the cell during the run",
    "peak_velocity_mps": "largest speed of a slice above the cell",
    "peak_entrainment_rate_mps": "largest bed-normal entrainment rate applied above the cell",
    "first_arrival_s": "when a slice first covered the cell's centre (empty: never)",
}


@quick_jit
def _bed_columns(result):
    """Per bed cell: x, initial and final bed, erosion depth, deposit thickness, in one
    compiled program (eagerly, each small operation would be dispatched, and compiled, on
    its own)."""
    return (result.path.x_centres, result.path.z0, result.final.z_bed, result.erosion_depth_m,
            result.deposit_thickness_m)


def write_profile(result, path: Path) -> None:
    """profile.csv: one row per bed cell (columns: PROFILE_COLUMNS). Needs a run with
    `RunoutConfig.track_peaks` (`jaxflow run` sets it)."""
    if result.final.peaks is None:
        raise ValueError("profile.csv needs per-cell peaks: run with RunoutConfig(track_peaks=True)")
    peaks = result.final.peaks
    cols = [np.asarray(v) for v in jax.device_get(_bed_columns(result)) + (
        peaks.height_m, peaks.speed_mps, peaks.rate_mps, peaks.arrival_s)]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(PROFILE_COLUMNS)
        for row in zip(*cols):
            w.writerow(["" if math.isinf(v) else f"{v:.9g}" for v in row])


def write_states(result, path: Path) -> None:
    """states.npz: the saved states, time x slice and time x cell, units in the names."""
    np.savez_compressed(
        path, t_s=np.asarray(result.t), x_interfaces_m=np.asarray(result.x),
        velocity_mps=np.asarray(result.u), volume_m3=np.asarray(result.volume),
        height_m=np.asarray(result.height), entrainment_rate_mps=np.asarray(result.rate),
        z_bed_m=np.asarray(result.z_bed), x_cells_m=np.asarray(_bed_columns(result)[0]))


TIMESERIES_COLUMNS = ("t_s", "front_x_m", "tail_x_m", "front_velocity_mps", "total_volume_m3",
                      "entrained_volume_m3", "max_flow_height_m", "max_entrainment_rate_mps")


@quick_jit
def _series(result):
    """The columns of timeseries.csv (TIMESERIES_COLUMNS), one value per saved state, in one
    compiled program."""
    return (result.t, result.front_x, result.tail_x, result.front_velocity,
            result.total_volume, result.total_volume - result.initial_volume_m3,
            jnp.max(result.height, axis=1), jnp.max(result.rate, axis=1))


def series(result) -> dict[str, np.ndarray]:
    """timeseries.csv's columns as NumPy arrays, by name."""
    return dict(zip(TIMESERIES_COLUMNS, map(np.asarray, jax.device_get(_series(result)))))


def write_timeseries(result, path: Path) -> None:
    cols = series(result)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for row in zip(*cols.values()):
            w.writerow([f"{v:.9g}" for v in row])


def _snapshots(result, n=5):
    t = np.asarray(result.t)
    last = int(np.searchsorted(t, float(result.final.t_stop))) if bool(result.stopped) else len(t) - 1
    return np.unique(np.linspace(0, min(last, len(t) - 1), n).astype(int))


_bed_elevation = quick_jit(bed_elevation)  # one program for every snapshot


def figure_data(scene: Scene, result, other=None, labels=("with entrainment", "without"),
                observations: dict | None = None) -> dict:
    """What `write_figures` draws, as NumPy arrays, numbers and strings (`_drawing`: the
    figures, drawn without JAX). `other`, `labels`, `observations`: as `write_figures`."""
    name = scene.data["scene"]["name"]
    recon = " (reconstructed profile)" if scene.data["scene"]["reconstructed_profile"] else ""
    drawn = ("t_s", "total_volume_m3", "entrained_volume_m3", "max_flow_height_m",
             "max_entrainment_rate_mps")
    runs = []
    for r, label in [(result, labels[0])] + ([(other, labels[1])] if other is not None else []):
        s = series(r)
        front0 = float(np.asarray(r.initial.x)[-1])
        runs.append({"label": label, "runout_m": s["front_x_m"] - front0,
                     "front_speed_mps": np.abs(s["front_velocity_mps"]),
                     **{k: s[k] for k in drawn}})
    xc, _, _, eroded, deposit = (np.asarray(v) for v in jax.device_get(_bed_columns(result)))
    snapshots = []
    for i in _snapshots(result):
        x = np.asarray(result.x[i])
        xm = (x[1:] + x[:-1]) / 2
        snapshots.append({"t_s": float(result.t[i]), "x_mid_m": xm,
                          "rate_mps": np.asarray(result.rate[i]),
                          "height_m": np.asarray(result.height[i]),
                          "z_bed_m": np.asarray(_bed_elevation(result.path, result.z_bed[i],
                                                               xm))})
    if observations is None:
        observations = summary(scene, result)["observations"]
    return {"title": f"{name}{recon}", "recon": recon, "runs": runs, "snapshots": snapshots,
            "x_cells_m": xc, "erosion_m": eroded, "deposit_m": deposit,
            "z_initial_m": np.asarray(result.path.z0),
            "z_rigid_m": np.asarray(result.path.z_rigid),
            "erosion_stations": [dict(st) for st in scene.data["observations"]["erosion_depth_m"]],
            "observations": observations}


def write_figures(scene: Scene, result, out: Path, other=None, labels=("with entrainment",
                                                                          "without"),
                  observations: dict | None = None) -> list[str]:
    """The thesis's figure set (Fig. 5-12 to 5-19 and their Ch. 6-7 twins) as PNGs
    (`_drawing.FIGURES`).

    With `other` (a second result), the time series of both are drawn side by side
    (Fig. 5-20, 6-23). `observations`: the run's summary's, if the caller has it (else
    the summary is computed here)."""
    return draw(figure_data(scene, result, other, labels, observations), out)


class AtomicDir:
    """Write into a temporary sibling folder; move it to `target` only on success."""

    def __init__(self, target: str | os.PathLike):
        self.target = Path(target)

    def __enter__(self) -> Path:
        parent = self.target.resolve().parent
        parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.", dir=parent))
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        try:
            self.target.mkdir(parents=True, exist_ok=True)
            for item in self.tmp.iterdir():
                dest = self.target / item.name
                if dest.is_dir():
                    shutil.rmtree(dest)
                os.replace(item, dest)
        finally:  # the temporary folder goes whether or not the move succeeded
            shutil.rmtree(self.tmp, ignore_errors=True)
        return False


def write_json(obj, path: Path) -> None:
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    path.write_text(json.dumps(clean(obj), indent=2) + "\n")
