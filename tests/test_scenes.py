"""Scenes: parsing, round trip, bad input (clear errors, nothing written), the shipped cases
through the CLI, and a golden summary."""

import csv
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from jaxflow import outputs
from jaxflow import scene as sc
from jaxflow.cli import main

CASES = sorted((Path(__file__).parent.parent / "cases").glob("*.toml"))
GOLDEN = Path(__file__).parent / "golden" / "usgs_flume_2009.summary.json"
EXPECTED = {"usgs_flume_2009", "tsing_shan_1990", "tsing_shan_sensitivity", "yigong_2000",
            "niumian_2008", "fjaerland_2004", "faucon_2003", "zymoetz_2002"}


def test_all_cases_shipped():
    assert {p.stem for p in CASES} == EXPECTED


@pytest.mark.parametrize("path", CASES, ids=lambda p: p.stem)
def test_case_parses_and_builds(path):
    s = sc.load(path)
    assert s.data["scene"]["name"] == path.stem
    assert s.data["scene"]["reconstructed_profile"] is True
    assert "reconstruct" in path.read_text().lower()
    s.path(), s.initial_state(), s.params(), s.config()
    # the thesis's results are kept apart from the observations
    assert not set(s.data["thesis_results"]) & {"value", "sd"}


@pytest.mark.parametrize("path", CASES, ids=lambda p: p.stem)
def test_dump_load_round_trip(path, tmp_path):
    s = sc.load(path)
    f = tmp_path / "again.toml"
    f.write_text(sc.dumps(s))
    assert sc.load(f).data == s.data


def _write(tmp_path, text):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    return f


BASE = (Path(__file__).parent.parent / "cases" / "usgs_flume_2009.toml").read_text()


def _mutate(section, key, value):
    raw = tomllib.loads(BASE)
    if value is None:
        del raw[section][key]
    else:
        raw.setdefault(section, {})[key] = value
    return sc.dumps(sc.Scene(raw))  # dumps writes whatever it is given


@pytest.mark.parametrize("section,key,value,message", [
    ("basal", "frictio_deg", 20.0, "did you mean 'friction_deg'"),
    ("basal", "friction_deg", None, "basal.friction_deg: missing"),
    ("basal", "friction_deg", "twenty", "expected a number"),
    ("basal", "rheology", "voelmy", "did you mean 'voellmy'"),
    ("source", "volume_m3", -6.0, "source.volume_m3: must be > 0"),
    ("source", "volume_m3", float("nan"), "must be finite"),
    ("material", "internal_friction_deg", 95.0, "internal_friction_deg: must be < 90"),
    ("source", "x_end_m", 500.0, "outside the profile"),
    ("profile", "x_m", [0.0, 66.86, 60.0, 71.86, 111.86], "must increase strictly"),
    ("source", "n_slices", 2.5, "expected an integer"),
    ("entrainment", "alpha0_mean_deg", 70.0, "outside the alpha0 support"),
    ("numerics", "scheme", "blocks", 'numerics.scheme = "blocks" has no energy form'),
    ("source", "end_fraction", 0.5, "source.end_fraction must lie in (0, 1/n_slices]"),
    ("numerics", "extrapolated_ends", "front",
     "numerics.extrapolated_ends: must be one of none, rear, both"),
])
def test_bad_scene_gives_clear_error(tmp_path, section, key, value, message, capsys):
    f = _write(tmp_path, _mutate(section, key, value))
    with pytest.raises(sc.SceneError, match=message.replace("(", r"\(").replace(")", r"\)")):
        sc.load(f)
    out = tmp_path / "out"
    assert main(["run", str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "Traceback" not in err
    assert not out.exists()  # nothing written


def test_unwritable_outputs_are_refused_before_anything_runs(tmp_path, capsys):
    """An --out that is a file where a folder is wanted, lies below a file, or is a folder
    where a file is wanted is refused by name before the scene is even read (the scene
    named here does not exist), and nothing is left behind; a folder whose move into
    place fails leaves no temporary folder either."""
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    never_read = str(tmp_path / "never_read.toml")
    refusals = [
        (["run", never_read, "--out", str(a_file)], "exists and is not a folder"),
        (["calibrate", never_read, "--out", str(a_file / "sub")], "is a file, not a folder"),
        (["profile", "dem.tif", "--points", "0,0 1,1", "--out", str(tmp_path)],
         "exists and is a folder"),
        (["bench", "--quick", "--markdown", str(a_file / "t.md")], "is a file, not a folder"),
    ]
    for argv, message in refusals:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, argv
    with pytest.raises(FileExistsError), outputs.AtomicDir(a_file) as tmp:
        (tmp / "summary.json").write_text("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_unknown_section_and_bad_toml(tmp_path):
    with pytest.raises(sc.SceneError, match=r"unknown section \[numeric\].*numerics"):
        sc.load(_write(tmp_path, BASE + "\n[numeric]\nt_end_s = 1.0\n"))
    with pytest.raises(sc.SceneError, match="not valid TOML"):
        sc.load(_write(tmp_path, BASE + "\n[basal\n"))
    with pytest.raises(sc.SceneError, match="no such scene file"):
        sc.load(tmp_path / "missing.toml")


def test_set_overrides(tmp_path, capsys):
    s = sc.load(CASES[0])
    assert s.with_overrides(["basal.friction_deg=12.5"]).data["basal"]["friction_deg"] == 12.5
    assert s.with_overrides(["basal.rheology=coulomb"]).data["basal"]["rheology"] == "coulomb"
    with pytest.raises(sc.SceneError, match="did you mean 'friction_deg'"):
        s.with_overrides(["basal.friction=12"])
    with pytest.raises(sc.SceneError, match="must be < 90"):
        s.with_overrides(["basal.friction_deg=90"])
    out = tmp_path / "out"
    assert main(["run", str(CASES[0]), "--out", str(out), "--set", "basal.nope=1"]) == 2
    assert "unknown key" in capsys.readouterr().err and not out.exists()


def test_profile_from_csv(tmp_path):
    raw = tomllib.loads(BASE)
    x, z = raw["profile"].pop("x_m"), raw["profile"].pop("z_m")
    raw["profile"]["csv"] = "profile.csv"
    (tmp_path / "profile.csv").write_text("x_m,z_m\n" + "".join(f"{a},{b}\n" for a, b in zip(x, z)))
    f = _write(tmp_path, sc.dumps(sc.Scene(raw)))
    assert sc.load(f).data["profile"]["x_m"] == x
    (tmp_path / "profile.csv").write_text("x,z\n0,1\n1,0\n")
    with pytest.raises(sc.SceneError, match="x_m,z_m"):
        sc.load(f)


@pytest.mark.slow
@pytest.mark.parametrize("path", CASES, ids=lambda p: p.stem)
def test_case_runs_from_cli(path, tmp_path):
    """Every case through `jaxflow run`; the figures (a few seconds each time) are drawn
    and checked for one case."""
    out = tmp_path / "out"
    figures = path.stem == "tsing_shan_1990"
    assert main(["run", str(path), "--out", str(out)] + ([] if figures else
                                                           ["--no-figures"])) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped"] is True
    assert abs(summary["mass_balance_error"]) < 1e-9
    for k in ("runout_distance_m", "max_front_velocity_mps", "final_volume_m3",
              "initial_volume_m3", "entrained_volume_m3", "max_entrainment_rate_mps",
              "max_erosion_depth_m", "max_flow_height_m", "max_deposit_thickness_m",
              "duration_s"):
        assert math.isfinite(summary[k])
    assert 0 < summary["max_deposit_thickness_m"] <= 1.01 * summary["max_flow_height_m"]
    if "lateral_spreading_correction" in summary:  # eq. [6-7] on the final deposit
        assert summary["max_deposit_thickness_corrected_m"] == pytest.approx(
            summary["lateral_spreading_correction"] * summary["max_deposit_thickness_m"])
    for name in ("velocity_runout", "volume", "height_rate", "slice_rate", "profiles",
                 "erosion", "observed"):
        assert (out / f"{name}.png").stat().st_size > 1000 if figures else not (
            out / f"{name}.png").exists()
    assert (out / "timeseries.csv").read_text().startswith("t_s,")
    for obs in summary["observations"].values():
        assert math.isfinite(obs["simulated"])
    assert len(summary["scene_sha256"]) == 64
    assert summary["changed_from_defaults"]["numerics.n_saves"] == {"value": 200, "default": 300}
    _check_profile_csv(out, summary)
    if path.stem == "usgs_flume_2009":
        _check_golden(summary)
    states = np.load(out / "states.npz")
    assert states["x_interfaces_m"].shape[0] == states["t_s"].shape[0]
    assert states["z_bed_m"].shape[1] == states["x_cells_m"].shape[0]


def _figure_sample() -> dict:
    """Small data of `outputs.figure_data`'s form."""
    t = np.linspace(0.0, 1.0, 8)
    run = {"label": "a", "runout_m": t, "t_s": t, "front_speed_mps": t,
           "total_volume_m3": t, "entrained_volume_m3": t, "max_flow_height_m": t,
           "max_entrainment_rate_mps": t}
    snap = {"t_s": 1.0, "x_mid_m": t, "rate_mps": t, "height_m": t, "z_bed_m": t}
    return {"title": "a", "recon": "", "runs": [run], "snapshots": [snap], "x_cells_m": t,
            "erosion_m": t, "deposit_m": t, "z_initial_m": t, "z_rigid_m": t,
            "erosion_stations": [{"x_m": 0.5, "value": 0.5, "sd": 0.1}],
            "observations": {"a": {"observed": 1.0, "sd": 0.1, "simulated": 1.0}}}


def test_figure_workers_draw_what_this_process_draws(tmp_path):
    """`_drawing.Workers`: the figures two worker processes draw are, byte for byte, those
    drawn here; a worker that dies before it gets its data leaves its figures to this
    process; an error after the data was sent ends the workers. `import jaxflow` and the drawing code import no JAX (the workers start
    first); the package's names and submodules load on first use."""
    import subprocess
    import sys

    from jaxflow import _drawing

    data = _figure_sample()
    folders = {k: tmp_path / k for k in ("here", "workers", "one_died")}
    for f in folders.values():
        f.mkdir()
    assert _drawing.draw(data, folders["here"]) == list(_drawing.FIGURES)
    with _drawing.Workers(2) as workers:
        workers.send(data, folders["workers"])
        assert workers.finish() == list(_drawing.FIGURES)
    with _drawing.Workers(2) as workers:
        dead = workers._jobs[0][0]
        dead.kill()
        dead.wait()
        workers.send(data, folders["one_died"])
        workers.finish()
    # an error between send and finish ends the workers
    with pytest.raises(RuntimeError), _drawing.Workers(2) as workers:
        workers.send(data, tmp_path)
        procs = [proc for proc, _ in workers._jobs]
        raise RuntimeError("the run failed")
    assert all(proc.poll() is not None for proc in procs)
    for name in _drawing.FIGURES:
        here = (folders["here"] / name).read_bytes()
        assert (folders["workers"] / name).read_bytes() == here, name
        assert (folders["one_died"] / name).read_bytes() == here, name
    subprocess.run([sys.executable, "-c", ("import sys, jaxflow, jaxflow._drawing; "
                                           "assert 'jax' not in sys.modules; "
                                           "jaxflow.simulate, "
                                           "jaxflow._rolling.rolling_coefficients")],
                   check=True)


def _check_profile_csv(out, summary):
    """profile.csv: its erosion depth read at each observed station is the summary's, and
    the peak flow height is never below the final deposit."""
    rows = list(csv.DictReader((out / "profile.csv").read_text().splitlines()))
    assert list(rows[0]) == list(outputs.PROFILE_COLUMNS)
    col = lambda k: np.array([float(r[k]) if r[k] else np.inf for r in rows])
    assert np.all(col("peak_flow_height_m") >= col("deposit_thickness_m"))
    assert np.all(col("erosion_depth_m") >= -1e-12)
    # (9 significant digits: elevations of 1000s of m are written to 1e-5 m)
    np.testing.assert_allclose(col("erosion_depth_m"), col("z_initial_m") - col("z_final_m"),
                               atol=1e-8 * np.max(np.abs(col("z_initial_m"))) + 1e-9)
    covered = col("deposit_thickness_m") > 0
    assert np.all(np.isfinite(col("first_arrival_s")[covered]))
    for key, o in summary["observations"].items():
        if key.startswith("erosion_depth_m@x="):
            x = float(key.split("=")[1])
            at = np.interp(x, col("x_m"), col("erosion_depth_m"))
            assert at == pytest.approx(o["simulated"], rel=1e-6, abs=1e-9), key


@pytest.mark.slow
def test_tsing_shan_further_and_faster_with_entrainment(tmp_path):
    out = tmp_path / "cmp"
    assert main(["compare", str(CASES[[p.stem for p in CASES].index("tsing_shan_1990")]),
                 "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    w, wo = s["with_entrainment"], s["without_entrainment"]
    assert w["runout_distance_m"] > wo["runout_distance_m"]
    assert w["max_front_velocity_mps"] > wo["max_front_velocity_mps"]
    assert w["final_volume_m3"] > 10 * wo["final_volume_m3"]


def _check_golden(got):
    """The flume's summary.json against the stored one. Regenerate with:
    jaxflow run cases/usgs_flume_2009.toml --out /tmp/golden &&
    cp /tmp/golden/summary.json tests/golden/usgs_flume_2009.summary.json"""
    want = json.loads(GOLDEN.read_text())
    # Tolerances from the measured rounding-level noise (8 runs with phi_b and phi moved by
    # up to 7e-11 deg; docs/hard_cases.md): the front's stop on the flat pad (runout, stop time,
    # peak height) moves by < 1e-4, the maxima over discrete steps and cells (peak rate,
    # max_stiffness) by ~1e-3; everything else by < 1e-11.
    loose = {"runout_distance_m": 1e-3, "duration_s": 1e-3, "max_flow_height_m": 1e-3,
             "max_entrainment_rate_mps": 1e-2, "max_stiffness": 1e-2, "steps_taken": 1e-2,
             "cfl_efficiency": 1e-2, "min_dt_s": 1e-2}
    for k, v in want.items():
        if k in ("wall_time_s",):
            continue
        if isinstance(v, float) or k == "steps_taken":
            assert got[k] == pytest.approx(v, rel=loose.get(k, 1e-5), abs=1e-12), k
        elif k != "observations":
            assert got[k] == v, k


def test_cli_version(capsys):
    from jaxflow import __version__

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxflow {__version__}"


def test_bench_cli_without_benchmarks_folder(tmp_path, capsys):
    assert main(["bench", "--benchmarks", str(tmp_path)]) == 2
    assert "--benchmarks" in capsys.readouterr().err


def test_bench_cli_refuses_an_unknown_section(capsys):
    """`--section` goes to benchmarks/bench.py, which names the sections it has."""
    with pytest.raises(SystemExit) as exit_:
        main(["bench", "--section", "nope"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--section" in err and "gradients" in err


TWIN = Path(__file__).parent / "data" / "twin_small.toml"


def _arrays(tree):
    import equinox as eqx
    import jax

    return [np.asarray(a) for a in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def test_executable_store_keeps_the_programs_result(tmp_path, monkeypatch):
    """`ExecutableStore`: a stored run is the program's run to the bit; a second store
    loads it from disk without compiling; a damaged file is compiled again; another
    static argument is another program; inside a trace the program runs as it is."""
    import dataclasses

    import jax

    from jaxflow._compiled import ExecutableStore
    from jaxflow._runout import simulate

    scene = sc.load(TWIN).with_overrides(["numerics.t_end_s=20", "numerics.n_saves=20"])
    path, s0, params = scene.inputs(prepared=True)
    cfg = scene.config()
    want = _arrays(simulate(path, s0, params, cfg))
    same = lambda got: all(np.array_equal(a, b) for a, b in zip(_arrays(got), want,
                                                               strict=True))
    assert same(ExecutableStore(tmp_path).call(simulate, path, s0, params, cfg))
    (stored,) = tmp_path.glob("*.bin")

    loader = ExecutableStore(tmp_path)
    monkeypatch.setattr(loader, "_compile", lambda *a: pytest.fail("compiled, not loaded"))
    assert same(loader.call(simulate, path, s0, params, cfg))
    monkeypatch.undo()

    stored.write_bytes(b"damaged")
    assert same(ExecutableStore(tmp_path).call(simulate, path, s0, params, cfg))
    # compiled again, and stored unless JAX's persistent cache gave it (`_compile`)
    assert not stored.exists() or stored.stat().st_size > 1000

    store, before = ExecutableStore(tmp_path), set(tmp_path.glob("*.bin"))
    store.call(simulate, path, s0, params, dataclasses.replace(cfg, cfl=0.1))
    assert len(set(tmp_path.glob("*.bin")) - before - {stored}) == 1
    # inside a trace the call is the function's own: the same program as tracing it
    # directly, so the same bits. (Not those of the whole run's program: XLA compiles the
    # one output's program apart, and its rounding may differ in the last bit.)
    traced = jax.jit(lambda p: store.call(simulate, path, s0, p, cfg).runout_distance_m)
    direct = jax.jit(lambda p: simulate(path, s0, p, cfg).runout_distance_m)
    assert float(traced(params)) == float(direct(params))
    np.testing.assert_allclose(float(traced(params)),
                               float(simulate(path, s0, params, cfg).runout_distance_m),
                               rtol=1e-12)


def test_executable_store_keeps_a_program_per_host_cpu(tmp_path, monkeypatch):
    """Machines of different CPUs sharing a store folder (a cluster's home directory) keep
    a program each: XLA compiles for the host CPU, whose model and flags are in the key."""
    import jax
    import jax.numpy as jnp

    from jaxflow import _compiled

    program = jax.jit(lambda x: jnp.cumsum(jnp.cos(x)))
    x = jnp.linspace(0.0, 1.0, 5)
    _compiled.ExecutableStore(tmp_path).call(program, x)
    (here,) = tmp_path.glob("*.bin")
    assert len(_compiled._host_cpu()) > 0
    try:
        monkeypatch.setattr(_compiled, "_host_cpu", lambda: "another cpu")
        _compiled._environment.cache_clear()
        other = _compiled.ExecutableStore(tmp_path)
        np.testing.assert_array_equal(np.asarray(other.call(program, x)),
                                      np.asarray(program(x)))
        assert here.exists() and len(set(tmp_path.glob("*.bin"))) == 2
    finally:
        monkeypatch.undo()
        _compiled._environment.cache_clear()
    assert _compiled.ExecutableStore(tmp_path).holds(program, x)


def test_executable_store_compiles_a_program_once_for_threads_asking_at_once(tmp_path):
    """Threads that ask an `ExecutableStore` for the same new program at the same time (the
    chains of a sampler) wait for one compilation; a failed one is tried again."""
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    import jax
    import jax.numpy as jnp

    from jaxflow._compiled import ExecutableStore

    program = jax.jit(lambda x: jnp.cumsum(jnp.sin(x)))
    x = jnp.linspace(0.0, 1.0, 7)
    store, compiles = ExecutableStore(tmp_path), []
    compile_ = store._compile

    def slow(*a):  # long enough for every thread to ask while it compiles
        compiles.append(threading.current_thread().name)
        time.sleep(0.3)
        return compile_(*a)

    store._compile = slow
    with ThreadPoolExecutor(4) as pool:
        out = list(pool.map(lambda _: store.call(program, x), range(4)))
    assert len(compiles) == 1
    for o in out:
        np.testing.assert_array_equal(np.asarray(o), np.asarray(program(x)))

    def fails(*a):
        raise RuntimeError("out of memory")

    failing = ExecutableStore(tmp_path / "other")
    failing._compile = fails
    with pytest.raises(RuntimeError, match="out of memory"):
        failing.call(program, x)
    del failing._compile  # the store's own again
    np.testing.assert_array_equal(np.asarray(failing.call(program, x)), np.asarray(program(x)))


def test_executable_store_prepares_from_shapes_in_the_background(tmp_path):
    """`ExecutableStore.prepare` with the arguments' shapes alone compiles the program once,
    in a background thread; the later `call` with arrays of those shapes waits for it and
    gives the program's result to the bit."""
    import threading

    import equinox as eqx

    from jaxflow._compiled import ExecutableStore
    from jaxflow._runout import simulate

    scene = sc.load(TWIN).with_overrides(["numerics.t_end_s=5", "numerics.n_saves=5"])
    path, s0, params = scene.inputs(prepared=True)
    cfg = scene.config()
    store, threads = ExecutableStore(tmp_path), []
    compile_ = store._compile
    store._compile = lambda *a: (threads.append(threading.current_thread().name),
                                 compile_(*a))[1]
    store.prepare(simulate, *eqx.filter_eval_shape(lambda *a: a, path, s0, params), cfg)
    got = _arrays(store.call(simulate, path, s0, params, cfg))
    assert len(threads) == 1 and threads[0].startswith("jaxflow")
    assert all(np.array_equal(a, b) for a, b in zip(
        got, _arrays(simulate(path, s0, params, cfg)), strict=True))
    assert store.holds(simulate, path, s0, params, cfg)


def test_quick_compilation_gives_the_defaults_results_to_rounding(tmp_path, monkeypatch):
    """`QUICK_COMPILE`: a `quick_jit` program and a store's `quick_compile` program give what XLA's
    default compilation gives (to rounding); the store keeps the two apart, unless XLA_FLAGS
    already set the options; inside a trace
    a `quick_jit` program is part of the traced one, its arguments traced or not; where XLA does not know an option,
    its defaults are used."""
    import jax
    import jax.numpy as jnp

    import jaxflow._compiled as jc
    from jaxflow._xla_flags import as_xla_flags

    def f(x):
        return jnp.cumsum(jnp.sin(x) * jnp.exp(-x))

    x = jnp.linspace(0.0, 3.0, 50)
    want = np.asarray(jax.jit(f)(x))
    close = lambda got: np.testing.assert_allclose(np.asarray(got), want, rtol=1e-13)
    close(jc.quick_jit(f)(x))
    close(jax.jit(jc.quick_jit(f))(x))
    close(jax.jit(lambda unused: jc.quick_jit(f)(x))(0.0))  # called with constants only
    program = jax.jit(f)
    # two programs where XLA_FLAGS leave the options to the store; one where they already
    # set them (the test suite's flags: the same program either way)
    for flags, kept in (("", 2), (" ".join(f"--{k}={v}" for k, v in
                                           as_xla_flags(jc.QUICK_COMPILE).items()), 1)):
        monkeypatch.setenv("XLA_FLAGS", flags)
        folder = tmp_path / str(kept)
        for quick in (False, True):
            close(jc.ExecutableStore(folder, quick_compile=quick).call(program, x))
        assert len(list(folder.glob("*.bin"))) == kept, flags
    monkeypatch.setattr(jc, "QUICK_COMPILE", {"xla_no_such_option": True})
    close(jc.quick_jit(f)(x))
    close(jc.ExecutableStore(tmp_path / "unknown", quick_compile=True).call(program, x))


def _scaled_by(c):
    return lambda a: c * a


def test_quick_programs_kept_in_a_store(tmp_path, monkeypatch):
    """Within `programs_kept_in(store)` a `quick_jit` program runs through the store: the
    same values, one file per program (two lambdas on one line with the same arguments
    are two programs), loaded by another store without compiling; outside it, inside a
    trace and for a function with a closure, nothing is kept."""
    import jax
    import jax.numpy as jnp

    import jaxflow._compiled as jc

    x = jnp.linspace(0.0, 1.0, 7)
    double, square = jc.quick_jit(lambda a: 2 * a), jc.quick_jit(lambda a: a * a)
    with jc.programs_kept_in(jc.ExecutableStore(tmp_path, quick_compile=True)):
        np.testing.assert_array_equal(np.asarray(double(x)), np.asarray(2 * x))
        np.testing.assert_array_equal(np.asarray(square(x)), np.asarray(x * x))
        np.testing.assert_array_equal(np.asarray(jax.jit(double)(x)), np.asarray(2 * x))
        for c in (2.0, 3.0):  # the closure's data and a default are not in the key
            for scaled in (jc.quick_jit(_scaled_by(c)), jc.quick_jit(lambda a, c=c: c * a)):
                np.testing.assert_array_equal(np.asarray(scaled(x)), np.asarray(c * x))
    kept = set(tmp_path.glob("*.bin"))
    assert len(kept) == 2
    np.testing.assert_array_equal(np.asarray(double(x + 1)), np.asarray(2 * (x + 1)))
    loader = jc.ExecutableStore(tmp_path, quick_compile=True)
    monkeypatch.setattr(loader, "_compile", lambda *a: pytest.fail("compiled, not loaded"))
    with jc.programs_kept_in(loader):
        np.testing.assert_array_equal(np.asarray(square(x + 1)), np.asarray((x + 1) ** 2))
    assert set(tmp_path.glob("*.bin")) == kept


@pytest.mark.slow
def test_run_from_the_executable_store_in_a_new_process(tmp_path):
    """`jaxflow run` twice in fresh processes: the second loads the run's programs and its
    outputs' from the store (LAPACK's calls included), compiles none, and writes the
    same files."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "JAXFLOW_CACHE_DIR": str(tmp_path / "cache")}
    kept = []
    for out in ("first", "second"):
        subprocess.run([sys.executable, "-m", "jaxflow.cli", "run", str(TWIN), "--no-figures",
                        "--out", str(tmp_path / out)], check=True, env=env,
                       capture_output=True)
        kept.append(sorted((tmp_path / "cache" / "executables").glob("*.bin")))
    assert kept[0] == kept[1] and len(kept[0]) > 2  # the run's two programs and the outputs'
    for name in ("timeseries.csv", "profile.csv", "states.npz"):
        assert (tmp_path / "first" / name).read_bytes() == (tmp_path / "second" /
                                                            name).read_bytes(), name


def test_lapack_table_without_scipy_linalg_then_scipy_as_usual():
    """The store's LAPACK initialisation (`_compiled._loads_safely`), asked for by four
    threads at once in a fresh process, loads SciPy's two Cython modules without the
    `scipy.linalg` package; a tridiagonal solve then runs, and a later `import
    scipy.linalg` and its Cython modules work as usual."""
    import subprocess
    import sys

    code = """
import sys
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import threading
from concurrent.futures import ThreadPoolExecutor
from jaxflow._compiled import _loads_safely
start = threading.Barrier(4)
def ask(_):
    start.wait()
    return _loads_safely()
with ThreadPoolExecutor(4) as pool:
    assert all(pool.map(ask, range(4)))
assert "scipy.linalg" not in sys.modules, "scipy.linalg imported"
x = jax.lax.linalg.tridiagonal_solve(jnp.array([0.0, 1.0]), jnp.array([4.0, 4.0]),
                                     jnp.array([1.0, 0.0]), jnp.array([[1.0], [2.0]]))
assert abs(float(x[0, 0]) - 2 / 15) < 1e-15 and abs(float(x[1, 0]) - 7 / 15) < 1e-15
import numpy as np
import scipy.linalg
import scipy.linalg.cython_blas as blas
from scipy.linalg import cython_lapack
assert blas.__pyx_capi__ and cython_lapack.__pyx_capi__
assert np.allclose(scipy.linalg.solve(2 * np.eye(2), np.ones(2)), 0.5)
"""
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stderr


def test_stored_scene_inputs_take_the_physical_numbers_as_arguments(tmp_path):
    """`Scene.inputs` through the store: another basal friction and α0 mean reuse the
    stored program (`argument_keys`), and each gives what the scene builds on its own (to
    rounding: there the numbers are constants that XLA folds). The rate table's nodes are
    compared as rates, to rounding of the largest: in ln E, a node where hardly a grain moves
    (E ~ 1e-8 of the largest) amplifies a rounding by ~1e7."""
    import equinox as eqx

    from jaxflow._compiled import ExecutableStore

    store = ExecutableStore(tmp_path)
    scene = sc.load(TWIN)
    other = scene.with_overrides(["basal.friction_deg=27.5", "entrainment.alpha0_mean_deg=22"])
    got = [s.inputs(prepared=True, store=store) for s in (scene, other)]
    assert len(store._programs) == 1  # (stored on disk unless JAX's own cache gave it)
    assert "basal.friction_deg" in sc.argument_keys(scene.data)
    table = lambda inputs: inputs[2].law.table.log_rate
    without_table = lambda inputs: eqx.tree_at(table, inputs, replace=np.zeros(0))
    for g, s in zip(got, (scene, other), strict=True):
        alone = s.inputs(prepared=True)
        for a, b in zip(_arrays(without_table(g)), _arrays(without_table(alone)), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300)
        rates, want = np.exp(table(g)), np.exp(table(alone))
        np.testing.assert_allclose(rates, want, rtol=1e-12, atol=1e-12 * want.max())
