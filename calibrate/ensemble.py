"""Probabilistic runout: many runs of a scene whose keys are drawn from distributions (or
taken from a posterior's draws), summarised as quantiles, exceedance curves and hazard
maps (`jaxflow ensemble`; docs/calibration.md).

Every member runs the same compiled program (a run with per-cell peaks); members are drawn
up front from one seeded generator, so the members, and every quantile, depend on the seed
only. `batch` members at a time are vmapped into one program and sharded over
the process's devices; `batch=1` (the default) runs them one at a time on each of
`threads` threads, side by side. Measured on the twin scene (docs/calibration.md), the
loop is the faster: under vmap a run computes its whole step budget, where one run alone
skips the finished part.

Under JAX's multi-process runtime (`jax.distributed.initialize`, one process per host:
`jaxflow ensemble --coordinator`), each process runs one contiguous share of the members on
its own devices and the shares are gathered in member order, so the results are those of
one process for the same seed (docs/benchmarks.md, "Ensembles on several hosts").
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

import jaxflow as jf
from jaxflow._cores import available_cores, map_on_cores
from jaxflow.distributions import Distribution, parse_assignments

from .problem import BUDGET_DOUBLINGS, Problem, simulated_outputs

FIGURES = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
           "max_erosion_depth_m")
ENVELOPES = ("peak_flow_height_m", "peak_velocity_mps", "erosion_depth_m")
QUANTILES = (0.05, 0.5, 0.95)

DEFAULT_THRESHOLDS = {"height_m": (0.5, 1.0, 2.0), "velocity_mps": (1.0, 5.0, 10.0),
                      "erosion_m": (0.5, 1.0, 2.0)}
# threshold name -> the per-cell quantity it applies to (posterior.ENVELOPES)
THRESHOLD_OF = {"height_m": "peak_flow_height_m", "velocity_mps": "peak_velocity_mps",
                "erosion_m": "erosion_depth_m"}


def parse_vary(items) -> dict[str, Distribution]:
    """`KEY=DIST` strings (the CLI's --vary) -> {key: Distribution}, each one drawable."""
    out = parse_assignments(items, "--vary")
    for key, dist in out.items():
        if dist.kind in ("uniform", "loguniform") and not dist.args:
            raise ValueError(f"--vary {key}={dist}: give the bounds, {dist.kind}(a,b)")
    return out


def parse_thresholds(items) -> dict[str, tuple[float, ...]]:
    """`name=v1,v2,...` strings (--thresholds) over DEFAULT_THRESHOLDS."""
    out = dict(DEFAULT_THRESHOLDS)
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in DEFAULT_THRESHOLDS:
            raise ValueError(f"--thresholds {item}: expected NAME=v1,v2,... with NAME one of "
                             f"{', '.join(DEFAULT_THRESHOLDS)}")
        try:
            values = tuple(sorted(float(v) for v in text.split(",")))
        except ValueError:
            raise ValueError(f"--thresholds {item}: the values must be numbers") from None
        if not values or not all(np.isfinite(values)):
            raise ValueError(f"--thresholds {item}: give finite values")
        out[name] = values
    return out


def draw_members(vary: dict[str, Distribution], n: int, seed: int) -> np.ndarray:
    """(n, len(vary)) parameter sets, each key from its own stream of one seeded generator."""
    rng = np.random.default_rng(seed)
    streams = rng.spawn(len(vary))
    return np.stack([d.draw(r, n) for d, r in zip(vary.values(), streams, strict=True)],
                    axis=1) if vary else np.zeros((n, 0))


@dataclass
class Members:
    """What every member gave: simulated observations, FIGURES, per-cell ENVELOPES."""

    params: np.ndarray  # (members, keys), user units
    observations: np.ndarray  # (members, observations)
    figures: np.ndarray  # (members, FIGURES)
    cells: np.ndarray  # (members, ENVELOPES, cells)
    unfinished: np.ndarray  # (members,) bool: the run ran out of its step budget
    time_s: float  # running the members (compiled)
    compile_s: float = 0.0  # making (or loading) the program
    threads: int = 1  # members run at once (`run_members`)

    @property
    def per_s(self) -> float:
        return len(self.params) / self.time_s if self.time_s > 0 else float("inf")

    def with_rows(self, rows: np.ndarray, other: Members) -> Members:
        """These members with `rows` replaced by `other`'s (run again), and its times added."""
        def put(a, b):
            a = a.copy()
            a[rows] = b
            return a
        return Members(self.params, put(self.observations, other.observations),
                       put(self.figures, other.figures), put(self.cells, other.cells),
                       put(self.unfinished, other.unfinished), self.time_s + other.time_s,
                       self.compile_s + other.compile_s, self.threads)


def run_members(problem: Problem, params: np.ndarray, *, batch: int = 1,
                threads: int | None = None, progress: Callable | None = None) -> Members:
    """Every parameter set (rows of `params`, the problem's free keys in user units) through
    one compiled program, `batch` at a time (see the module docstring), `threads` batches
    at once, each called from a thread of its own (default: one per core this process may
    run on; a run occupies about one core, and XLA runs the calls side by side); with
    several JAX processes each runs its share (`process_share`) and every process returns
    all members. The members do not depend on `threads`."""
    threads = available_cores() if threads is None else int(threads)
    params = np.asarray(params, dtype=float).reshape(len(params), len(problem.free))
    n = len(params)
    rows = process_share(n, jax.process_count(), jax.process_index())
    mine, out = params[rows], []
    arg = lambda chunk: jnp.asarray(chunk[0]) if batch == 1 else _sharded(np.concatenate(
        [chunk, np.repeat(chunk[-1:], batch - len(chunk), axis=0)]))
    t0 = time.perf_counter()
    run = _program(problem, batch, arg(mine[:batch]))
    if jax.process_count() > 1:  # the runs' time starts when every process has compiled
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("jaxflow ensemble: compiled")
    t1 = time.perf_counter()
    chunks = [mine[start:start + batch] for start in range(0, len(mine), batch)]
    done = 0
    for chunk, got in zip(chunks, map_on_cores(lambda c: jax.device_get(run(arg(c))), chunks,
                                               threads)):
        out.append(tuple(a[None] for a in got) if batch == 1 else
                   tuple(a[:len(chunk)] for a in got))
        done += len(chunk)
        if progress is not None:
            progress(min(1.0, done / len(mine)))
    got = [np.concatenate([o[i] for o in out]) for i in range(4)]
    if jax.process_count() > 1:
        got = [_gathered(a, n) for a in got]
    obs, figs, cells, unfinished = got
    return Members(params, obs, figs, cells, unfinished.astype(bool),
                   time.perf_counter() - t1, t1 - t0, threads)


def finish_members(problem: Problem, m: Members, *, batch: int = 1,
                   threads: int | None = None,
                   progress: Callable | None = None) -> tuple[Members, str | None]:
    """The members whose run ran out of its step budget, run again with the budget doubled
    (at most `BUDGET_DOUBLINGS` times), so that the budget follows the runs; and a note
    where it was raised (None where every member finished in the scene's). The budget is a
    static size of the members' program, so each doubling compiles it anew; members that
    finished keep their outputs. Those still unfinished stay flagged in `m.unfinished`."""
    start, raised = problem.config.step_budget, int(np.sum(m.unfinished))
    for _ in range(BUDGET_DOUBLINGS):
        redo = np.flatnonzero(m.unfinished)
        if not len(redo):
            break
        problem = problem.with_step_budget(2 * problem.config.step_budget)
        again = run_members(problem, m.params[redo], batch=batch, threads=threads,
                            progress=progress)
        m = m.with_rows(redo, again)
    if problem.config.step_budget == start:
        return m, None
    return m, (f"{raised} of {len(m.params)} members ran out of the step budget of {start}; "
               f"they ran again with up to {problem.config.step_budget} steps "
               "(numerics.max_steps)")


def process_share(n: int, processes: int, index: int) -> np.ndarray:
    """The member rows process `index` of `processes` runs: a contiguous block of
    ceil(n / processes), its indices clipped to the last member so that every process
    runs as many rows (the repeats are dropped when the shares are gathered)."""
    per = -(-n // processes)
    return np.minimum(np.arange(index * per, (index + 1) * per), n - 1)


def _gathered(a: np.ndarray, n: int) -> np.ndarray:
    """Every process's share of the members (`process_share`), in member order."""
    from jax.experimental import multihost_utils

    every = np.asarray(multihost_utils.process_allgather(a))  # (processes, per, ...)
    return every.reshape(-1, *a.shape[1:])[:n]


def _sharded(x: np.ndarray):
    """A batch laid out over the process's devices along its first axis (where it divides)."""
    devices = jax.local_devices()
    if len(devices) < 2 or len(x) % len(devices):
        return jnp.asarray(x)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("members",))
    spec = jax.sharding.PartitionSpec("members")
    return jax.device_put(x, jax.sharding.NamedSharding(mesh, spec))


def _member(problem: Problem, p):
    """At p: the simulated observations, the whole-run FIGURES, per bed cell the peak
    flow height, peak velocity and erosion depth (the run tracks per-cell peaks), and
    whether the run ran out of its step budget before its end."""
    params, state = problem.model(p)
    config = dataclasses.replace(problem.config, track_peaks=True)
    r = jf.simulate(problem.path, state, params, config)
    cells = jnp.stack([r.final.peaks.height_m, r.final.peaks.speed_mps, r.erosion_depth_m])
    obs = simulated_outputs(r, problem.obs) if problem.obs else jnp.zeros(0)
    return obs, jnp.stack([getattr(r, k) for k in FIGURES]), cells, r.ran_out_of_steps


def _program(problem: Problem, batch: int, example):
    """The members' compiled program for `batch`, made once per problem (ahead of time, so
    its compile is timed apart from the runs). Through the problem's store where there is
    one and a single process on a single device runs it (the store does not key a
    program by its inputs' sharding)."""
    cache = problem.__dict__.setdefault("_member_programs", {})
    if batch not in cache:
        one = lambda p: _member(problem, p)
        program = jax.jit(one if batch == 1 else jax.vmap(one))
        if problem.store is None or jax.process_count() > 1 or len(jax.local_devices()) > 1:
            cache[batch] = program.lower(example).compile()
        else:
            key = f"ensemble members, batch {batch}: {problem.constants}"
            problem.store.ready(program, example, key=key)
            cache[batch] = lambda x: problem.store.call(program, x, key=key)
    return cache[batch]


def _stats(x: np.ndarray) -> dict:
    q05, q50, q95 = np.quantile(x, QUANTILES)
    return {"mean": float(np.mean(x)), "sd": float(np.std(x, ddof=1)) if len(x) > 1 else 0.0,
            "q05": float(q05), "q50": float(q50), "q95": float(q95)}


def summarise(problem: Problem, m: Members) -> dict:
    """`outputs` (FIGURES and the front speed at every observation station -> mean, sd,
    q05, q50, q95) and `runout_exceedance` (P(runout > x) at each member's runout)."""
    outputs = {k: _stats(m.figures[:, j]) for j, k in enumerate(FIGURES)}
    for j, o in enumerate(problem.obs):
        if o.name == "front_velocity_mps":
            outputs[f"front_velocity_mps@x={o.x_m:g}"] = _stats(m.observations[:, j])
    runout = np.sort(m.figures[:, FIGURES.index("runout_distance_m")])
    exceed = {"runout_m": runout.tolist(),
              "p_exceed": [float(np.mean(runout > r)) for r in runout]}
    return {"outputs": outputs, "runout_exceedance": exceed}


def hazard(m: Members, thresholds: dict[str, tuple[float, ...]]) -> dict[str, np.ndarray]:
    """Per bed cell, the fraction of members whose quantity exceeds each threshold:
    column name `p_<name>_gt_<threshold>` -> (cells,)."""
    out = {}
    for name, values in thresholds.items():
        x = m.cells[:, ENVELOPES.index(THRESHOLD_OF[name])]
        for v in values:
            out[f"p_{name}_gt_{v:g}"] = np.mean(x > v, axis=0)
    return out
