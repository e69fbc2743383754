"""A back-analysis problem: a scene, its free parameters and the observations to fit.

Free parameters are scene keys by dotted name (`basal.friction_deg`, ...), each mapped to
the leaf of the model it sets (:data:`SETTERS`) and bounded through a smooth transform of an
unconstrained variable z: p = lo + (hi - lo) sigmoid(z), or its log-space twin for scale
parameters (:data:`LOG_SCALE`). The residuals are the observations' misfits divided by their
stated uncertainties, the final volume in log: r = (ln V_sim - ln V_obs) / (sd / V_obs).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxflow as jf
from jaxflow.scene import OBS_SCALARS, OBS_STATIONS, Scene, SceneError

DEFAULT_FREE = ("entrainment.alpha0_mean_deg", "basal.friction_deg", "basal.turbulence_ms2")
FLOAT64_NEEDED = (
    "calibrate.Problem needs float64: call jax.config.update('jax_enable_x64', True) before "
    "loading the scene (the jaxflow CLI does). In float32 the runs' tangents are not "
    "reliable: fjaerland_2004's Jacobian is NaN (docs/hard_cases.md, Precision)")


def _law_leaf(get):
    def where(q):
        if q.law is None or not isinstance(q.law, jf.RollingLaw):
            raise SceneError("this parameter needs the rolling entrainment law "
                             "(entrainment.law = 'rolling')")
        return get(q.law.bed)
    where.sets_law = True
    return where


# dotted key -> (where-function on RunoutParams, (user value, scene) -> model value)
SETTERS: dict[str, tuple[Callable, Callable]] = {
    "basal.friction_deg": (lambda q: q.basal_friction_rad, lambda v, _: jnp.deg2rad(v)),
    "basal.turbulence_ms2": (lambda q: q.turbulence_ms2, lambda v, _: v),
    "material.internal_friction_deg": (lambda q: q.internal_friction_rad,
                                       lambda v, _: jnp.deg2rad(v)),
    "material.unit_weight_knm3": (lambda q: q.density_kgm3, lambda v, _: v * 1000 / jf.GRAVITY),
    "entrainment.bulking_ratio": (lambda q: q.bulking_ratio, lambda v, _: v),
    "entrainment.alpha0_mean_deg": (_law_leaf(lambda b: b.alpha0.mean_rad),
                                    lambda v, _: jnp.deg2rad(v)),
    "entrainment.alpha0_sd_rad": (_law_leaf(lambda b: b.alpha0.sd_rad), lambda v, _: v),
    # R from d50 by the scene's rule (`entrainment.grain_radius`, jaxflow.GRAIN_RADIUS)
    "entrainment.d50_mm": (_law_leaf(lambda b: b.grain.radius_m), lambda v, scene: v / 1000
                           * jf.GRAIN_RADIUS[scene.data["entrainment"]["grain_radius"]]),
    "entrainment.particle_density_kgm3": (_law_leaf(lambda b: b.grain.density_kgm3),
                                          lambda v, _: v),
}
STATE_KEYS = ("source.volume_m3",)
# the keys that set a leaf of the entrainment law (their Jacobian columns need the tangent of
# the law as a run prepares it: the rolling law's rate table)
LAW_KEYS = frozenset(k for k, (where, _) in SETTERS.items()
                     if getattr(where, "sets_law", False))
LOG_SCALE = {"basal.turbulence_ms2", "entrainment.d50_mm", "source.volume_m3"}


def default_bounds(scene: Scene, key: str) -> tuple[float, float]:
    """Physical bounds for a free key (user units)."""
    if key == "entrainment.alpha0_mean_deg":
        x, z = scene.data["profile"]["x_m"], scene.data["profile"]["z_m"]
        steepest = max(math.degrees(math.atan2(z[i - 1] - z[i], x[i] - x[i - 1]))
                       for i in range(1, len(x)))
        return 0.5, min(60.0, 89.0 - max(steepest, 0.0))
    table = {
        "basal.friction_deg": (1.0, 45.0), "basal.turbulence_ms2": (20.0, 5000.0),
        "material.internal_friction_deg": (5.0, 50.0), "material.unit_weight_knm3": (12.0, 27.0),
        "entrainment.bulking_ratio": (1.0, 2.0), "entrainment.alpha0_sd_rad": (0.01, 1.0),
        "entrainment.d50_mm": (0.1, 3000.0), "entrainment.particle_density_kgm3": (1500., 3500.),
    }
    if key in table:
        return table[key]
    if key == "source.volume_m3":
        v = scene.data["source"]["volume_m3"]
        return v / 3, v * 3
    raise SceneError(f"--free {key}: not a continuous model parameter; free keys are "
                     f"{', '.join(list(SETTERS) + list(STATE_KEYS))}")


def scene_value(scene: Scene, key: str) -> float:
    section, name = key.split(".", 1)
    return float(scene.data[section][name])


@dataclass
class Observation:
    name: str  # scene observation key
    value: float
    sd: float
    x_m: float | None = None  # station

    @property
    def label(self):
        return self.name if self.x_m is None else f"{self.name}@x={self.x_m:g}"


def observations_of(scene: Scene) -> list[Observation]:
    obs = []
    for name in OBS_SCALARS:
        o = scene.data["observations"][name]
        if o:
            obs.append(Observation(name, o["value"], o["sd"]))
    for name in OBS_STATIONS:
        for st in scene.data["observations"][name]:
            obs.append(Observation(name, st["value"], st["sd"], st["x_m"]))
    return obs


def simulated_outputs(result, obs: Sequence[Observation]):
    """The simulated counterpart of each observation, differentiable."""
    out = []
    for o in obs:
        if o.name == "front_velocity_mps":
            out.append(result.front_speed_at(o.x_m))
        elif o.name == "erosion_depth_m":
            out.append(jnp.interp(o.x_m, result.path.x_centres, result.erosion_depth_m))
        else:
            out.append(getattr(result, o.name))
    return jnp.stack(out)


OUTPUTS = ("runout_distance_m", "final_volume_m3", "max_front_velocity_mps",
           "max_entrainment_rate_mps", "max_flow_height_m", "max_erosion_depth_m")


_max_slope = jax.jit(lambda path: path.max_slope_rad())  # (eagerly: a program per operation)


@eqx.filter_jit
def _prepared_law_and_tangents(law, law_dots, slope_max_rad):
    """The law prepared for a run (`EntrainmentLaw.prepare`: the rolling law's rate table)
    and its forward-mode tangents, one per row of `law_dots`."""
    prepare = lambda law: law.prepare(slope_max_rad)
    return jax.vmap(lambda d: jax.jvp(prepare, (law,), (d,)), out_axes=(None, 0))(law_dots)


# At most this many doublings of a step budget that ran out: the CLI's fits
# (`resolution.with_budget_for`) and ensembles (`ensemble.finish_members`).
BUDGET_DOUBLINGS = 4


class Problem:
    """A scene with free keys and observations; builds the differentiable maps."""

    def __init__(self, scene: Scene, free: Sequence[str] = DEFAULT_FREE,
                 bounds: dict[str, tuple[float, float]] | None = None, *,
                 need_free: bool = True, store=None):
        """`store`: an `ExecutableStore` (`jaxflow._compiled`) to keep the compiled programs
        of `compiled` between processes (the CLI passes its own); None compiles them in
        every process."""
        if not jax.config.jax_enable_x64:
            raise RuntimeError(FLOAT64_NEEDED)
        self.scene = scene
        self.store = store
        self.free = tuple(free)
        if len(set(self.free)) != len(self.free):
            raise SceneError("--free lists a key twice")
        self.path, self.state0, self.params0 = scene.inputs()
        if self.params0.law is None:
            self.free = tuple(k for k in self.free if not k.startswith("entrainment."))
        if need_free and not self.free:  # (an ensemble may vary nothing)
            raise SceneError("no free parameters left to calibrate")
        self.bounds = {k: (bounds or {}).get(k) or default_bounds(scene, k) for k in self.free}
        for k, (lo, hi) in self.bounds.items():
            if not lo < hi:
                raise SceneError(f"bounds for {k}: lower {lo} must be below upper {hi}")
        self.obs = observations_of(scene)
        self.config = scene.config()
        for k in self.free:
            if k in SETTERS:
                SETTERS[k][0](self.params0)  # raises a clear error if the leaf is absent
        self.p_scene = np.array([scene_value(scene, k) for k in self.free])

    # --- transforms ------------------------------------------------------------------------
    def to_p(self, z):
        out = []
        for i, k in enumerate(self.free):
            lo, hi = self.bounds[k]
            s = jax.nn.sigmoid(z[i])
            if k in LOG_SCALE:
                out.append(jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * s))
            else:
                out.append(lo + (hi - lo) * s)
        return jnp.stack(out)

    def log_abs_dp_dz(self, z):
        """log |dp_i / dz_i| of `to_p`, per key: log((hi - lo) s (1 - s)), times p (the log
        of ln p's span) for log-scale keys; s = sigmoid(z), in log_sigmoid for stability."""
        out = []
        for i, k in enumerate(self.free):
            lo, hi = self.bounds[k]
            log_s_1s = jax.nn.log_sigmoid(z[i]) + jax.nn.log_sigmoid(-z[i])
            if k in LOG_SCALE:
                span = math.log(hi) - math.log(lo)
                out.append(math.log(lo) + span * jax.nn.sigmoid(z[i]) + math.log(span)
                           + log_s_1s)
            else:
                out.append(math.log(hi - lo) + log_s_1s)
        return jnp.stack(out)

    def range_fractions(self, p) -> np.ndarray:
        """Where each of p lies in its key's range, in the transform's coordinate (log for
        log-scale keys): 0 at the lower bound, 1 at the upper; sigmoid(z) of `to_z`."""
        out = []
        for i, k in enumerate(self.free):
            lo, hi = self.bounds[k]
            v = np.clip(float(p[i]), lo, hi)
            out.append((math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo))
                       if k in LOG_SCALE else (v - lo) / (hi - lo))
        return np.asarray(out)

    def to_z(self, p):
        z = []
        for f in self.range_fractions(p).tolist():
            f = min(max(f, 1e-9), 1 - 1e-9)
            z.append(math.log(f / (1 - f)))
        return np.asarray(z)

    # --- the model as a function of the free parameters --------------------------------
    def model(self, p):
        """(RunoutParams, RunoutState) with the free keys set to p (user units)."""
        params, state = self.params0, self.state0
        for i, k in enumerate(self.free):
            if k in SETTERS:
                where, convert = SETTERS[k]
                params = eqx.tree_at(where, params, convert(p[i], self.scene))
            elif k == "source.volume_m3":
                state = eqx.tree_at(lambda s: s.volume, state,
                                    state.volume * p[i] / self.scene.data["source"]["volume_m3"])
        return params, state

    def with_step_budget(self, steps: int) -> Problem:
        """The same problem with a step budget of `steps` (`numerics.max_steps`)."""
        scene = self.scene.with_overrides([f"numerics.max_steps={int(steps)}"])
        return Problem(scene, self.free, self.bounds, need_free=False, store=self.store)

    def run(self, p, law=None):
        """The run at p; `law`: the entrainment law already prepared for it (its rate
        table made outside, see `_forward_jacobian`), else it is prepared in the run."""
        params, state = self.model(p)
        if law is not None:
            params = eqx.tree_at(lambda q: q.law, params, law)
        return jf.simulate(self.path, state, params, self.config)

    def outputs(self, p, law=None):
        r = self.run(p, law)
        return jnp.stack([getattr(r, k) for k in OUTPUTS])

    @property
    def observed(self):
        """(values, sds) of the observations as arrays: the compiled programs take them as
        inputs, so problems that differ only in what was observed (twins, noisy copies)
        share one program."""
        return (np.asarray([o.value for o in self.obs], dtype=float),
                np.asarray([o.sd for o in self.obs], dtype=float))

    def residuals_p(self, p, observed=None, law=None):
        return self.residuals_of(self.run(p, law), observed)

    def residuals_of(self, result, observed=None):
        """The residuals of a run's `result` against the observations (`observed`: their
        (values, sds), default this problem's)."""
        if not self.obs:
            raise SceneError("the scene declares no observations to calibrate against")
        value, sd = self.observed if observed is None else observed
        sim = simulated_outputs(result, self.obs)
        out = []
        for j, o in enumerate(self.obs):
            if o.name == "final_volume_m3":
                out.append((jnp.log(jnp.maximum(sim[j], 1e-12)) - jnp.log(value[j]))
                           / (sd[j] / value[j]))
            else:
                out.append((sim[j] - value[j]) / sd[j])
        return jnp.stack(out)

    def residuals(self, z, observed=None, law=None):
        return self.residuals_p(self.to_p(z), observed, law)

    def misfit(self, z, observed=None):
        """1/2 sum r^2: the one definition of the misfit."""
        return 0.5 * jnp.sum(self.residuals(z, observed) ** 2)

    # --- the compiled programs every caller shares (fit, laplace, the CLI) ------------------
    def _forward_jacobian(self, fn, to_p):
        """q -> (fn(q), d fn / d q) by forward mode (a jvp per column, the primal once), for
        fn(q, law=) with q the free parameters (z, or p where `to_p` is the identity) and
        law the prepared entrainment law. The law is prepared, with its tangents, by
        `_prepared_law_and_tangents`: a program of its own that every problem with the same
        law shares (the rolling law's rate table and its tangents are a third of a Jacobian
        program's compile time, measured on Tsing Shan); the run's program takes them as
        inputs. Only the columns of :data:`LAW_KEYS` carry a tangent of the law; with none
        free, the law is prepared once and held fixed in the jvp."""
        slope_max = _max_slope(self.path)
        cols = [i for i, k in enumerate(self.free) if k in LAW_KEYS]
        law_of = lambda q: self.model(to_p(q))[0].law

        def law_and_dots(q):  # the unprepared law and its tangent per column of `cols`
            basis = jnp.eye(q.shape[0], dtype=q.dtype)[jnp.asarray(cols)]
            return jax.vmap(lambda t: jax.jvp(law_of, (q,), (t,)), out_axes=(None, 0))(basis)

        def with_law(q, law, law_dots, *extra):  # law_dots: one row per column of `cols`
            n = q.shape[0]
            dots = jax.tree.map(lambda d: jnp.zeros((n,) + d.shape[1:], d.dtype)
                                .at[jnp.asarray(cols)].set(d), law_dots)
            return jax.vmap(lambda t, d: jax.jvp(lambda q, l: fn(q, *extra, law=l), (q, law),
                                                 (t, d)), out_axes=(None, 1))(jnp.eye(n), dots)

        def with_fixed_law(q, law, *extra):
            return jax.vmap(lambda t: jax.jvp(lambda q: fn(q, *extra, law=law), (q,), (t,)),
                            out_axes=(None, 1))(jnp.eye(q.shape[0], dtype=q.dtype))

        what = f"{fn.__name__} and Jacobian in {to_p.__name__}"
        call = self._stored(what)
        if self.params0.law is None:
            run = jax.jit(with_fixed_law)
            return lambda q, *extra: call(run, q, None, *extra)
        if not cols:  # the law does not depend on q: prepared once, on the first call
            run = jax.jit(with_fixed_law)
            law = functools.cache(lambda: jf.prepare(self.path, self.params0).law)
            return lambda q, *extra: call(run, q, law(), *extra)
        dots, run = jax.jit(law_and_dots), jax.jit(with_law)
        prepare = (_prepared_law_and_tangents if self.store is None else  # (no constants)
                   functools.partial(self.store.call, _prepared_law_and_tangents))
        ahead = [self.store is not None]

        def jacobian(q, *extra):
            law, law_dots = dots(q)
            if ahead[0]:  # a store without them: the run's program compiles beside the table's
                ahead[0] = False
                if not self.store.holds(_prepared_law_and_tangents, law, law_dots, slope_max):
                    shapes = eqx.filter_eval_shape(_prepared_law_and_tangents, law, law_dots,
                                                   slope_max)
                    self._stored(what, ahead=True)(run, q, *shapes, *extra)
            prepared, prepared_dots = prepare(law, law_dots, slope_max)
            return call(run, q, prepared, prepared_dots, *extra)

        return jacobian

    def _stored(self, what: str, ahead: bool = False):
        """`call(program, *args)`: program(*args), through `self.store` where there is
        one, keyed by what the program holds as constants besides its arguments
        (`constants`: the scene's data, from which the path, source and parameters are
        built, the free keys and their bounds, the observations' names and stations) and
        `what` it computes. With `ahead`, the call only starts loading or
        compiling the program in the background (`ExecutableStore.prepare`)."""
        if self.store is None:
            return lambda program, *args: None if ahead else program(*args)
        key = f"{what}: {self.constants}"
        method = self.store.prepare if ahead else self.store.call
        return lambda program, *args: method(program, *args, key=key)

    @functools.cached_property
    def constants(self) -> str:
        """What the problem's programs hold as constants besides their arguments, as a repr
        (`_stored`'s key): the scene's data, the free keys and their bounds, and the
        observations' names and stations. The observed values and sds are the programs'
        arguments (`observed`), so the scene's observations table is left out: twins and
        noisy copies of a scene share their programs."""
        data = {k: v for k, v in self.scene.data.items() if k != "observations"}
        return repr((self.free, sorted(self.bounds.items()),
                     [(o.name, o.x_m) for o in self.obs], data))

    def compile_ahead(self, z) -> None:
        """Start loading or compiling the residuals' program for points like `z` in the
        background, so that with a store it overlaps the Jacobian's (`fit` calls it first;
        without a store, nothing happens)."""
        if self.store is None:
            return
        self._stored("residuals", ahead=True)(self._made_programs()["residuals"],
                                              np.asarray(z, dtype=float), self.observed)

    def residuals_and_jacobian(self, z):
        """(r, d r / d z) in one forward-mode pass."""
        return self.compiled["residuals_and_jacobian"](z)

    @property
    def compiled(self):
        """`residuals`, `residuals_and_jacobian` and the reverse-mode `value_and_grad` of
        the misfit, as functions of z; `misfit` from the residuals' program
        (`residuals_and_jacobian_at` takes the observations as its second argument);
        `outputs` and `outputs_and_jacobian` of :data:`OUTPUTS` in user units p;
        `p_and_dp_dz` (`to_p` and `dp_dz` at a batch of points, for the host). The
        programs are made once per problem and take the observations as inputs, so the
        copies of `with_values` share them."""
        prog, observed = self._made_programs(), self.observed
        outputs, residuals = self._stored("outputs"), self._stored("residuals")
        r = lambda z: residuals(prog["residuals"], z, observed)
        return {**prog,
                "outputs": lambda p: outputs(prog["outputs"], p),
                "residuals": r,
                "misfit": lambda z: 0.5 * np.sum(np.asarray(r(z)) ** 2),
                "residuals_and_jacobian": lambda z: prog["residuals_and_jacobian_at"](
                    z, observed),
                "value_and_grad": lambda z: prog["value_and_grad"](z, observed)}

    def _made_programs(self) -> dict:
        """The programs behind `compiled`, made on the first call (copies share them)."""
        if not hasattr(self, "_programs"):
            self._programs = {
                "outputs": jax.jit(self.outputs),
                "outputs_and_jacobian": self._forward_jacobian(self.outputs, lambda p: p),
                "residuals": jax.jit(self.residuals),
                "residuals_and_jacobian_at": self._forward_jacobian(self.residuals, self.to_p),
                "value_and_grad": jax.jit(jax.value_and_grad(self.misfit)),
                "p_and_dp_dz": jax.jit(jax.vmap(lambda z: (self.to_p(z), self.dp_dz(z))))}
        return self._programs

    def with_values(self, values) -> Problem:
        """A copy that observed `values` (the same observations, stations and sds): a twin
        or a noisy copy, sharing this problem's compiled programs."""
        new = copy.copy(self)
        new.obs = [dataclasses.replace(o, value=float(v))
                   for o, v in zip(self.obs, values, strict=True)]
        return new

    def dp_dz(self, z):
        """d p / d z of the bounding transform (diagonal), for Jacobians in user units."""
        return jnp.diagonal(jax.jacfwd(self.to_p)(jnp.asarray(z)))

    def p_and_dp_dz(self, zs) -> tuple[np.ndarray, np.ndarray]:
        """`to_p` and `dp_dz` at each row of `zs` (points, free keys), in one compiled
        program."""
        p, dp = self.compiled["p_and_dp_dz"](jnp.asarray(zs))
        return np.asarray(p), np.asarray(dp)

    def jacobian_p(self, p):
        """d r / d p (user units) at p, through the shared forward-mode program."""
        z = self.to_z(p)
        r, jac_z = self.compiled["residuals_and_jacobian"](z)
        return np.asarray(r), np.asarray(jac_z) / self.p_and_dp_dz(z[None])[1][0][None, :]

    def simulated_from_residuals(self, r):
        """The simulated counterpart of each observation, recovered from its residual."""
        out = []
        for o, ri in zip(self.obs, np.asarray(r), strict=True):
            if o.name == "final_volume_m3":
                out.append(float(math.exp(ri * o.sd / o.value + math.log(o.value))))
            else:
                out.append(float(o.value + ri * o.sd))
        return out
