"""The energy-based Lagrangian slice runout with entrainment (thesis Ch. 5 §5.3-5.4).

N slices between N+1 interfaces on the path; each slice carries a volume V_i and a mean
velocity u_i along its base. One step (`step`), in order:

1. Geometry from the current bed: each slice's chord slope theta_i and base length l_i,
   slope-normal depth h_i = V_i / (W l_i) ([5-14] with the slope's cos; the horizontal
   V_i / (W dx_i) of [5-14] as written with `flow_depth="horizontal"`), curvature
   kappa_i = -(d theta / ds) from the interface slopes (only with `curvature=True`).
2. Interface velocities U_{i+1/2}: mass-weighted means of the neighbours; free ends take
   their slice's, or with `extrapolated_ends` the line through the two end slices'
   velocities where that stretches the end slice (`_slice_interfaces`, docs/model.md §2).
3. Earth pressure at each inner interface, P = 1/2 k gamma cos(theta) hbar^2 W, with k from
   the interface's compression rate c = -(u_{i+1} - u_i) / (l_i + l_{i+1}) * 2:
   k = k0 + tanh(c / c_ref) (k_p - k0) in compression and k0 + tanh(c / c_ref)(k0 - k_a) in
   extension - a smooth transition between Rankine's active and passive states (as DAN's
   strain-dependent k; a hard switch chatters). k0 = 1 - sin(phi) (Jaky). P = 0 at the
   free ends. The transition is stiff (dP/d(u_i+1 - u_i) ~ 1/c_ref): the velocity update
   is linearly implicit in it (`_implicit_increment`, one tridiagonal solve), so the step
   and its tangent stay stable at the CFL limit; with `implicit_newton` the implicit step
   is solved by Newton steps with a line search (`_newton_steps`).
4. Momentum form m du/dt = m g sin(theta) + P_{i-1/2} - P_{i+1/2} - T (docs/model.md §2
   item 4). With `energy_form=True` (default) the energy form [5-12] is used away from rest:
   [5-12] divided by u equals the momentum form plus X/u, where
   X = P_L (U_L - u) - P_R (U_R - u) + 1/2 m g cos(theta) h e_zz + int tau e dV
   is the deformation work (zero for a uniformly straining slice: the identity tested in
   tests/test_runout.py). The step adds (X/m) u / (u^2 + c^2): the energy form for |u| >> c,
   the momentum form at and near rest, smooth between (no singular 1/u). The blend speed
   c^2 = u_e^2 + tau |X/m| grows with the deformation power: the term's slope in u is at most
   1/tau (u_e = 0.1 m/s alone gave ~1e3 /s on Yigong, where |X/m| reaches ~15 m^2/s^3, and
   tangents grew by 1e140 - docs/hard_cases.md); the energy form is thus used where the
   kinetic energy per mass u^2 exceeds the deformation work done in tau. Where the term damps
   (negative slope) the step is linearly implicit in it (see `step`).
5. Basal resistance T = N tan(phi_b) [+ gamma u^2 l W / xi for Voellmy], N = m (g cos(theta)
   + kappa u^2) (>= 0). Applied semi-implicitly: Coulomb friction can stop a slice and hold
   it but never reverse it; the Voellmy drag is implicit (unconditionally stable).
6. Entrainment (§5.4.2): basal shear stress tau_b = T / (l W) of a moving slice at the start
   of the step -> the law's rate E (slope-normal; every step by default, or held for
   `entrain_every` steps) -> a vertical lowering E dt / cos(theta) demanded of the bed cells
   under the slice's footprint (its base, or its displacement s when s > b: Fig. 5-3),
   limited by the erodible layer; the volume removed is bulked by the bulking ratio and
   added to the slice; entrained mass enters at rest (m u conserved, the default), free of
   that cost (`entrained_momentum="free"`), or with the slice's kinetic energy conserved
   (`"energy"`: [5-12] read literally with a varying mass, du = -u dm / (2 m));
   docs/model.md §2 item 7. With `erosion_at_rest` (the thesis's reading, §5.6.3) every
   slice with depth erodes under its Coulomb [+ Voellmy] stress, held or not, without the
   taper, and a mass at rest is not frozen: the bed under it erodes until `t_end_s`.
7. Positions: interfaces move by U cos(theta) dt with the new velocities (symplectic Euler);
   with `odd_even_damping` the inner ones by U + dU, the odd-even correction of
   `_odd_even_shift` (docs/model.md §2c).

With `scheme="blocks"` the velocities live on the N+1 interfaces instead (DAN's boundary
blocks, `_blocks_momentum`, docs/model.md §2a): items 2-5 run on the blocks, each carrying
half of its two slices' masses and pushed by their own side forces; items 1, 6 and 7 are
shared. Momentum form only (there [5-12] and the momentum form coincide).

Time step: dt = min(dt_max, C min_i l_i / (|u_i| + sqrt(k_p g cos(theta) h_i))), the
slice-crossing (CFL) criterion with the pressure-wave speed (docs/model.md §2), with C = `cfl`
(default 0.2: at 0.4 the front of Tsing Shan went 1.6 % further than converged,
docs/benchmarks.md),
recomputed every step (and differentiated with the state), and cut so that steps land exactly on the save
times. With the interslice coupling implicit (item 3), the Voellmy drag implicit and the
energy form's damping implicit (item 4), nothing stiffer than the CFL criterion is left
explicit, so dt_max (0.25 s) only bounds the step of a slow or resting mass. `simulate`
runs save interval after save interval, each with a budget of steps that are skipped
(`lax.cond`) once the interval is done; the run reports the steps taken, the mean
dt / dt_CFL and whether the budget ran out before the end. The mass has stopped when every
slice is held by static friction, or when its kinetic energy has stayed below
`stop_kinetic_fraction` of its peak for `stop_hold_s` (docs/model.md §2, Stopping: the
rate-based k of item 3 lets a mass held on a slope steeper than its basal friction creep
very slowly; the hold time keeps the turning points of an oscillating mass from counting);
`duration_s` is when it went quiet. The state is frozen (later steps are skipped) only in
static equilibrium, where nothing moves anyway (and not at all with `erosion_at_rest`,
where the bed under a resting mass keeps eroding): freezing a merely quiet mass would make the
outputs jump with the parameters and break their gradients. A quiet mass keeps creeping
until `t_end_s`, at steps of up to dt_max.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import Literal, NamedTuple, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _validate as check
from ._compiled import quick_jit
from ._grain import GRAVITY
from ._laws import EntrainmentLaw, FlowAtBed
from ._path import FlowPath, _cell_coordinate, _lerp_uniform, bed_elevation, width_at

Rheology = Literal["voellmy", "coulomb"]
EarthPressure = Literal["rankine", "savage_hutter", "isotropic"]
Scheme = Literal["slices", "blocks"]
Ends = Literal["none", "rear", "both"]
EXTRAPOLATED_ENDS = get_args(Ends)  # `extrapolated_ends`' choices
Saved = Array | np.ndarray  # a saved series: on the device, or joined on the host


class RunoutConfig(eqx.Module):
    """Numerical and structural choices: all static (changing one recompiles). These
    defaults are the scene schema's too (`jaxflow.scene`): one source.

    Effects switched off here are absent from the compiled step, not multiplied by zero.
    """

    rheology: Rheology = eqx.field(static=True, default="voellmy")
    scheme: Scheme = eqx.field(static=True, default="slices")
    earth_pressure: EarthPressure = eqx.field(static=True, default="rankine")
    curvature: bool = eqx.field(static=True, default=True)
    energy_form: bool = eqx.field(static=True, default=True)
    entrained_momentum: Literal["at_rest", "free", "energy"] = eqx.field(static=True,
                                                                         default="at_rest")
    flow_depth: Literal["slope_normal", "horizontal"] = eqx.field(static=True,
                                                                 default="slope_normal")
    erosion_at_rest: bool = eqx.field(static=True, default=False)
    cfl: float = eqx.field(static=True, default=0.2)
    dt_max_s: float = eqx.field(static=True, default=0.25)
    t_end_s: float = eqx.field(static=True, default=300.0)
    n_saves: int = eqx.field(static=True, default=300)
    max_steps: int = eqx.field(static=True, default=0)  # the step budget; 0: `step_budget`
    entrain_every: int = eqx.field(static=True, default=1)  # steps between rate updates
    energy_speed_mps: float = eqx.field(static=True, default=0.1)  # u_e of step 4
    energy_time_s: float = eqx.field(static=True, default=1.0)  # tau of step 4 (s)
    strain_rate_ref: float = eqx.field(static=True, default=0.05)  # c_ref of step 3 (1/s)
    implicit_newton: int = eqx.field(static=True, default=0)  # `_newton_steps`
    stop_kinetic_fraction: float = eqx.field(static=True, default=1e-3)
    stop_hold_s: float = eqx.field(static=True, default=5.0)
    end_at_stop: bool = eqx.field(static=True, default=False)  # `freezes_when_stopped`
    checkpoint: bool = eqx.field(static=True, default=True)
    track_peaks: bool = eqx.field(static=True, default=False)  # per-cell peaks (`CellPeaks`)
    bed_window_cells: int = eqx.field(static=True, default=128)  # `bed_windows`; 0: whole bed
    odd_even_damping: float = eqx.field(static=True, default=0.0)  # beta of `_odd_even_shift`
    hold_speed_mps: float = eqx.field(static=True, default=0.0)  # u_h of `_resist`; 0: exact
    extrapolated_ends: Ends = eqx.field(static=True, default="none")  # `_slice_interfaces`

    def __check_init__(self):
        for name in ("t_end_s", "dt_max_s", "cfl"):
            check.positive(name, getattr(self, name))
        for name in ("n_saves", "entrain_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.bed_window_cells < 0:
            raise ValueError(f"bed_window_cells must be >= 0 (0: the whole bed), got "
                             f"{self.bed_window_cells}")
        if self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0 (0: automatic), got {self.max_steps}")
        if self.implicit_newton < 0:
            raise ValueError(f"implicit_newton must be >= 0 (0: the linearly implicit step), "
                             f"got {self.implicit_newton}")
        if not 0 <= self.odd_even_damping * self.cfl <= 0.25:
            raise ValueError(f"odd_even_damping must be >= 0 and at most 0.25 / cfl (the "
                             f"odd-even mode then decays without overshoot, docs/model.md "
                             f"§2c), got {self.odd_even_damping} with cfl = {self.cfl}")
        if self.hold_speed_mps < 0:
            raise ValueError(f"hold_speed_mps must be >= 0 (0: the exact Coulomb hold), got "
                             f"{self.hold_speed_mps}")
        if self.extrapolated_ends not in EXTRAPOLATED_ENDS:
            raise ValueError(f"extrapolated_ends must be one of {EXTRAPOLATED_ENDS}, got "
                             f"{self.extrapolated_ends!r}")
        if self.scheme == "blocks" and self.extrapolated_ends != "none":
            raise ValueError("extrapolated_ends is for scheme='slices': the boundary blocks "
                             "carry the free ends' velocities themselves (docs/model.md §2a)")
        if self.scheme == "blocks" and self.odd_even_damping > 0:
            raise ValueError("odd_even_damping is for scheme='slices': the boundary blocks "
                             "have no odd-even mode to damp (docs/model.md §2a)")
        if self.scheme == "blocks" and self.energy_form:
            raise ValueError("scheme='blocks' has no energy form (there [5-12] equals the "
                             "momentum form, docs/model.md §2a): set energy_form=False "
                             "(effects.energy_form = false in a scene) with it")

    @property
    def step_budget(self) -> int:
        """`max_steps`, or automatically the steps dt_max allows over t_end, one landing on
        each save time and CFL_STEPS more for the steps the criterion shortens."""
        if self.max_steps:
            return self.max_steps
        return math.ceil(self.t_end_s / self.dt_max_s) + self.n_saves + CFL_STEPS

    @property
    def freezes_at_rest(self) -> bool:
        """Whether a mass in static equilibrium is frozen (its later steps skipped): not
        with `erosion_at_rest`, where the bed under it keeps eroding until `t_end_s`."""
        return not self.erosion_at_rest

    @property
    def freezes_when_stopped(self) -> bool:
        """With `end_at_stop`: whether a stopped mass (held, or quiet for `stop_hold_s`) is
        frozen, its later steps skipped; not with `erosion_at_rest` (as `freezes_at_rest`).
        Off by default: a quiet mass can still creep and erode (docs/model.md §2,
        Stopping; the measured differences in docs/benchmarks.md)."""
        return self.end_at_stop and self.freezes_at_rest

    @property
    def groups_per_save(self) -> int:
        """Groups of GROUP_STEPS steps available to each save interval."""
        return max(1, math.ceil(self.step_budget / (self.n_saves * GROUP_STEPS)))


GROUP_STEPS = 8  # steps per group: a group whose save interval is done is skipped whole
CFL_STEPS = 20000  # the automatic budget's allowance for CFL-limited steps


class RunoutParams(eqx.Module):
    """Physical parameters (array leaves: differentiable). Angles in radians.

    `law` is the entrainment law or `None` (no entrainment compiled at all).
    `turbulence_ms2` is unused (and may be any value) with the Coulomb rheology.
    """

    basal_friction_rad: Float[Array, ""]
    turbulence_ms2: Float[Array, ""]
    internal_friction_rad: Float[Array, ""]
    density_kgm3: Float[Array, ""]
    bulking_ratio: Float[Array, ""]
    law: EntrainmentLaw | None

    @classmethod
    def from_units(cls, *, basal_friction_deg, turbulence_ms2=500.0, internal_friction_deg,
                   unit_weight_knm3, bulking_ratio=1.0, law=None) -> RunoutParams:
        """From user units, refusing bad values with a ValueError naming the argument."""
        check.in_range("basal_friction_deg", basal_friction_deg, 0.0, 90.0, hi_open=True)
        check.positive("turbulence_ms2", turbulence_ms2)
        check.in_range("internal_friction_deg", internal_friction_deg, 0.0, 90.0, hi_open=True)
        check.positive("unit_weight_knm3", unit_weight_knm3)
        check.positive("bulking_ratio", bulking_ratio)
        f = lambda v: jnp.asarray(v, dtype=float)
        return cls(jnp.deg2rad(f(basal_friction_deg)), f(turbulence_ms2),
                   jnp.deg2rad(f(internal_friction_deg)), f(unit_weight_knm3) * 1000 / GRAVITY,
                   f(bulking_ratio), law)


class CellPeaks(eqx.Module):
    """Per bed cell, over a run: the largest slope-normal flow height, speed and
    entrainment rate of the slice above the cell's centre, and when a slice first covered
    it (inf: never). Tracked only with `RunoutConfig.track_peaks` (absent otherwise)."""

    height_m: Float[Array, " cells"]
    speed_mps: Float[Array, " cells"]
    rate_mps: Float[Array, " cells"]
    arrival_s: Float[Array, " cells"]

    @classmethod
    def empty(cls, path: FlowPath) -> CellPeaks:
        zero = jnp.zeros_like(path.z0)
        return cls(zero, zero, zero, jnp.full_like(path.z0, jnp.inf))


def slice_over_cells(path: FlowPath, x):
    """For each cell centre: the index of the slice above it, and whether one is."""
    return _slice_over(path.x_centres, x)


def _slice_over(xc, x):
    i = jnp.clip(jnp.searchsorted(x, xc, side="right") - 1, 0, x.shape[0] - 2)
    return i, (xc >= x[0]) & (xc < x[-1])


def _update_peaks(path: FlowPath, config: RunoutConfig, peaks: CellPeaks, x, h, u, rate, t
                  ) -> CellPeaks:
    """The peaks folded with the slices' h, |u| and rate at time t over the cells under
    them (`_under_mass`: the others cannot change)."""
    def update(q, window, p: CellPeaks):
        i, on = _slice_over(window(path.x_centres), x)
        over = lambda v: jnp.where(on, v[i], 0.0)
        return None, CellPeaks(height_m=jnp.maximum(p.height_m, over(h)),
                               speed_mps=jnp.maximum(p.speed_mps, over(jnp.abs(u))),
                               rate_mps=jnp.maximum(p.rate_mps, over(rate)),
                               arrival_s=jnp.where(on & jnp.isinf(p.arrival_s), t, p.arrival_s))

    return _under_mass(path, config, x, update, peaks)[1]


class RunoutState(eqx.Module):
    x: Float[Array, " n_if"]  # interface positions (horizontal, m), n + 1 of them
    u: Float[Array, " nu"]  # velocities along the base (m/s): per slice, or per
    # boundary block (interface) with scheme="blocks" (`slice_velocity` gives the slices')
    volume: Float[Array, " n"]  # slice volumes (m^3)
    z_bed: Float[Array, " cells"]  # bed elevation at cell centres (m)
    t: Float[Array, ""]
    stopped: Array  # bool: every slice held by static friction
    eroded_m3: Float[Array, ""]  # bed volume removed so far (before bulking)
    rate: Float[Array, " n"]  # entrainment rate of the last step (m/s)
    max_front_speed: Float[Array, ""]
    max_rate: Float[Array, ""]
    max_height: Float[Array, ""]
    t_stop: Float[Array, ""]
    dt: Float[Array, ""]
    min_dt: Float[Array, ""]
    max_stiffness: Float[Array, ""]  # max over steps of dt * lambda_k (see `step`): < 2 wanted
    peak_kinetic_j: Float[Array, ""]
    quiet_since: Float[Array, ""]  # when kinetic energy last fell below the stop fraction
    held_all: Array  # bool: static equilibrium (every slice held): the state is frozen
    steps: Array  # int: steps taken
    cfl_sum: Float[Array, ""]  # sum over steps of dt / dt_cfl (the criterion's step)
    peaks: CellPeaks | None = None  # with `RunoutConfig.track_peaks` only


# The state's scalar fields. The step loops carry them packed in one vector (`_packed`):
# XLA's CPU backend updates each loop-carried scalar in a kernel of its own, and a kernel
# costs ~0.1 µs whatever it computes; one vector is updated by one (docs/benchmarks.md,
# "The state's scalars in one vector").
_SCALARS = ("t", "stopped", "eroded_m3", "max_front_speed", "max_rate", "max_height",
            "t_stop", "dt", "min_dt", "max_stiffness", "peak_kinetic_j", "quiet_since",
            "held_all", "steps", "cfl_sum")


def _packed(s: RunoutState) -> tuple[dict, Array]:
    """(the state's other fields, its `_SCALARS` in one vector of `t`'s dtype). The vector
    is built by selects rather than a stack, which XLA fuses into one kernel (a stack of
    scalars it compiles as a kernel per scalar and a concatenate). Exact: the flags are 0
    or 1, and the step count is a whole number, exact below 2^24 steps in float32 and 2^53
    in float64."""
    others = {f.name: getattr(s, f.name) for f in dataclasses.fields(s)
              if f.name not in _SCALARS}
    slot = jnp.arange(len(_SCALARS))
    vec = jnp.zeros(len(_SCALARS), dtype=s.t.dtype)
    for i, name in enumerate(_SCALARS):
        vec = jnp.where(slot == i, jnp.asarray(getattr(s, name), dtype=vec.dtype), vec)
    return others, vec


def _unpacked(carry: tuple[dict, Array], like: RunoutState) -> RunoutState:
    """The state of a `_packed` carry, each scalar in the dtype it has in `like`."""
    others, vec = carry
    return RunoutState(**others, **{name: vec[i].astype(getattr(like, name).dtype)
                                    for i, name in enumerate(_SCALARS)})


def _safe(x, ok, fill=1.0):
    return jnp.where(ok, x, fill)


def earth_pressure_coefficients(phi, delta=None, kind: EarthPressure = "rankine"):
    """(k_a, k_p): Rankine (1 -+ sin phi)/(1 +- sin phi), or Savage-Hutter
    2 sec^2(phi) [1 -+ sqrt(1 - cos^2(phi) sec^2(delta))] - 1 with bed friction delta <= phi
    (docs/model.md §2 item 3; docs/verification.md B5); "isotropic": k = 1 (the hydrostatic benchmarks)."""
    if kind == "isotropic":
        return jnp.ones_like(phi), jnp.ones_like(phi)
    if kind == "rankine":
        s = jnp.sin(phi)
        return (1 - s) / (1 + s), (1 + s) / (1 - s)
    root = jnp.sqrt(jnp.maximum(1 - jnp.cos(phi) ** 2 / jnp.cos(delta) ** 2, 0.0))
    sec2 = 1 / jnp.cos(phi) ** 2
    return 2 * sec2 * (1 - root) - 1, 2 * sec2 * (1 + root) - 1


def _chords(path: FlowPath, z_bed, x):
    """Each slice's chord: horizontal width dx, drop dz (positive downhill), base length."""
    zi = bed_elevation(path, z_bed, x)
    dx = jnp.maximum(jnp.diff(x), 1e-9)
    dz = zi[:-1] - zi[1:]
    return dx, dz, jnp.sqrt(dx**2 + dz**2)


def slice_geometry(path: FlowPath, z_bed, x):
    """Chord slope, base length, horizontal width and centre of each slice."""
    dx, dz, length = _chords(path, z_bed, x)
    return jnp.arctan2(dz, dx), length, dx, (x[1:] + x[:-1]) / 2


def _mean_direction(cos_t, sin_t):
    """(cos, sin) of the N+1 interface slopes of `_interface_values`: the mean of the two
    neighbours' angles inside, the end slices' at the ends. cos((a+b)/2) is the bisector's,
    (cos a + cos b, sin a + sin b) normalised (|a - b| < pi: the chords point downstream),
    so a step evaluates no trigonometric function on it."""
    c, s = cos_t[1:] + cos_t[:-1], sin_t[1:] + sin_t[:-1]
    r = jnp.sqrt(c**2 + s**2)
    return (jnp.concatenate([cos_t[:1], c / r, cos_t[-1:]]),
            jnp.concatenate([sin_t[:1], s / r, sin_t[-1:]]))


def _interface_values(per_slice):
    """Values at the N+1 interfaces: means inside, the end slices' at the free ends."""
    inner = (per_slice[1:] + per_slice[:-1]) / 2
    return jnp.concatenate([per_slice[:1], inner, per_slice[-1:]])


def _normal_acc(config: RunoutConfig, g: _Slices, u):
    """N / m = g cos(theta) + kappa u^2 (>= 0), kappa = -(d theta / ds) from the interface
    slopes; the curvature term is compiled only with `config.curvature`."""
    normal = GRAVITY * g.cos_t
    if config.curvature:
        normal = jnp.maximum(normal - (g.theta_if[1:] - g.theta_if[:-1]) / g.length * u**2,
                             0.0)
    return normal


def deformation_work(p_left, p_right, u_if, u, m, rho, cos_t, h, length, width, k_bar):
    """X of [5-12]: what the energy form adds to u times the momentum form (W).

    X = P_L (U_L - u) - P_R (U_R - u)      side forces working on the slice's strain
        + 1/2 m g cos(theta) h e_zz          potential energy released as the slice thins
        - int tau_ij e_ij dV                 internal dissipation, 1/2 gamma' h^2 l W (k-1) eps
    with eps = (U_R - U_L) / l the extension rate (e_zz = eps for an incompressible slice)
    and gamma' = rho g cos(theta). Zero for a uniformly straining slice with k_L = k_R = k
    (docs/model.md §2 item 4).
    """
    eps = (u_if[1:] - u_if[:-1]) / length
    return (p_left * (u_if[:-1] - u) - p_right * (u_if[1:] - u)
            + 0.5 * m * GRAVITY * cos_t * h * eps
            + 0.5 * rho * GRAVITY * cos_t * h**2 * length * width * (k_bar - 1) * eps)


def energy_form_power(m, u, theta, h, p_left, p_right, u_if, rho, length, width, k_bar):
    """The right-hand side of [5-12] without the basal term -T u, term by term (W):
    m g u sin(theta) + 1/2 m g h e_zz + P_L U_L - P_R U_R - int tau e dV (the side forces
    are slope-parallel here, so the thesis's cos(theta_L), cos(theta_R) are 1)."""
    cos_t = jnp.cos(theta)
    eps = (u_if[1:] - u_if[:-1]) / length
    return (m * GRAVITY * u * jnp.sin(theta) + 0.5 * m * GRAVITY * cos_t * h * eps
            + p_left * u_if[:-1] - p_right * u_if[1:]
            + 0.5 * rho * GRAVITY * cos_t * h**2 * length * width * (k_bar - 1) * eps)


def _implicit_increment(m, coupling, damping, acc, dt):
    """The velocity increment du of the linearly implicit (Rosenbrock-Euler) step

        (M (1 + dt D) + dt K) du = dt M acc,

    M = diag(m), D = diag(damping) the energy form's damping (item 4), K the stiffness
    matrix of the interslice coupling: P_{j} depends on u_{j+1} - u_j through k with slope
    -coupling_j, so K is the symmetric tridiagonal K_ii = c_{i-1/2} + c_{i+1/2},
    K_{i,i+1} = -c_{i+1/2} (zero at the free ends). It is positive semi-definite, so the
    step damps the stiff relative modes of neighbouring slices at any dt (the explicit step
    needed dt * lambda < 2, lambda = c (1/m_i + 1/m_i+1): ~1e3 1/s on 1 m slices). One
    LAPACK tridiagonal solve (`jax.lax.linalg.tridiagonal_solve`, differentiable)."""
    if coupling.shape[0] == 0:  # one slice: no interfaces
        return dt * acc / (1 + dt * damping)
    dtc = dt * coupling
    zero = jnp.zeros(1, dtype=dtc.dtype)
    left, right = jnp.concatenate([zero, dtc]), jnp.concatenate([dtc, zero])
    diag = m * (1 + dt * damping) + left + right
    rhs = (dt * m * acc)[:, None]
    return jax.lax.linalg.tridiagonal_solve(-left, diag, -right, rhs)[:, 0]


def _entrainment_rate(params: RunoutParams, config: RunoutConfig, theta, h, normal_acc, u,
                      dt_e):
    """The law's bed-normal rate under every slice from the state at the start of the step
    (item 6; with `entrain_every` > 1 it is held for that many steps).

    The basal shear stress of a moving slice is its resistance stress,
    tau_b = rho h (g cos(theta) + kappa u^2) tan(phi_b) [+ rho g u^2 / xi]; a slice at rest
    (held by static friction: u = 0 exactly) has none and does not erode. The rate of a
    stress-driven law tapers to zero over the last ~u_e of motion, u^2 / (u^2 + u_e^2): the
    Coulomb stress (and so the rate) would otherwise stay finite until the step a slice is
    held and then jump to zero, making the eroded volume depend on a discrete stopping step
    that no gradient sees. Negligible above a few u_e (0.1 m/s by default)."""
    rho = params.density_kgm3
    tau_b = rho * normal_acc * h * jnp.tan(params.basal_friction_rad)
    if config.rheology == "voellmy":
        tau_b = tau_b + rho * GRAVITY * u**2 / params.turbulence_ms2
    if config.erosion_at_rest:  # the thesis's reading: the stress under every slice
        acting = h > 1e-9
    else:
        acting = (u != 0) & (h > 1e-9)
        tau_b = jnp.where(acting, tau_b, 0.0)
    flow = FlowAtBed(shear_stress_pa=tau_b, slope_rad=theta, height_m=h, speed_mps=jnp.abs(u),
                     density_kgm3=jnp.broadcast_to(rho, h.shape))
    rate = params.law.rate(flow, dt_e)
    if params.law.tapers_at_rest and not config.erosion_at_rest:
        rate = rate * u**2 / (u**2 + config.energy_speed_mps**2)
    return jnp.where(acting, rate, 0.0)


class _Slices(NamedTuple):
    """What a step reads off the state before moving it (item 1)."""

    theta: Array  # chord slope
    cos_t: Array
    sin_t: Array
    length: Array  # base length
    width: Array  # channel width at the centre (a scalar where constant)
    h: Array  # flow depth (`flow_depth`)
    h_ok: Array  # h > 1e-9
    m: Array  # mass
    m_safe: Array  # mass, 1 where zero
    theta_if: Array  # interface slopes
    cos_if: Array  # their cos and sin (`_mean_direction`)
    sin_if: Array


def _slices(path: FlowPath, params: RunoutParams, config: RunoutConfig, s: RunoutState) -> _Slices:
    dx, dz, length = _chords(path, s.z_bed, s.x)
    # cos and sin from the chord's sides: XLA recomputes an elementwise cos in every
    # kernel that reads it, and a step has a dozen such kernels.
    theta, cos_t, sin_t = jnp.arctan2(dz, dx), dx / length, dz / length
    width = width_at(path, (s.x[1:] + s.x[:-1]) / 2)
    h = flow_depth(config, s.volume, width, length, dx)
    m = params.density_kgm3 * s.volume
    return _Slices(theta, cos_t, sin_t, length, width, h, h > 1e-9, m, _safe(m, m > 0),
                   _interface_values(theta), *_mean_direction(cos_t, sin_t))


def _own_side_pressure(params: RunoutParams, g: _Slices):
    """1/2 gamma cos(theta_i) h_i^2 W_i: a slice's side force per unit k from its own depth
    (the boundary blocks' P_i / k_i, §2a; the odd-even correction's, §2c)."""
    return 0.5 * params.density_kgm3 * GRAVITY * g.cos_t * g.h**2 * g.width


def _wave_speed(k_p, cos_t, h):
    """The pressure-wave speed sqrt(k_p g cos(theta) h) of the time step, floored (dt is
    differentiated, and sqrt's slope at 0 is infinite)."""
    return jnp.sqrt(k_p * GRAVITY * cos_t * jnp.maximum(h, 1e-12))


def _time_step(config: RunoutConfig, s: RunoutState, g: _Slices, speed, k_p, t_target):
    """(dt, dt_free, dt_cfl, lands): the slice-crossing (CFL) criterion dt_cfl with each
    slice's speed, capped by dt_max (dt_free), cut to end exactly on `t_target` (`lands`)."""
    wave = _wave_speed(k_p, g.cos_t, g.h)
    # dt is differentiated with the state it depends on: the gradients are those of the
    # computed (discrete) run, which central differences of the run reproduce.
    dt_cfl = config.cfl * jnp.min(g.length / (speed + wave + 1e-9))
    dt_free = jnp.minimum(config.dt_max_s, dt_cfl)
    remaining = t_target - s.t
    lands = remaining <= dt_free
    dt = jnp.where(lands, jnp.maximum(remaining, 0.0), dt_free)
    return dt, dt_free, dt_cfl, lands


def _interslice_pressure(params: RunoutParams, config: RunoutConfig, u, g: _Slices, k_a,
                         k_p):
    """Item 3 at the inner interfaces: (P, k, the coupling c_j = -dP_j / d(u_j+1 - u_j) >= 0
    that the implicit step treats, and lambda = max c_j (1/m_j + 1/m_j+1) over moving
    pairs, the explicit step's stability number per unit dt, for `max_stiffness`).
    P = k p_unit, p_unit = 1/2 gamma cos(theta) h^2 W."""
    h_in = (g.h[1:] + g.h[:-1]) / 2
    w_in = (g.width[1:] + g.width[:-1]) / 2 if jnp.ndim(g.width) else g.width
    p_unit = 0.5 * params.density_kgm3 * GRAVITY * g.cos_if[1:-1] * h_in**2 * w_in
    if config.earth_pressure == "isotropic":  # P does not depend on u: nothing implicit
        return p_unit, jnp.ones(u.shape[0] - 1), jnp.zeros(0), jnp.zeros(())
    gap = (g.length[1:] + g.length[:-1]) / 2
    k_in, dk_dc = _k_transition(params, config, k_a, k_p, -(u[1:] - u[:-1]) / gap)
    coupling = p_unit * dk_dc / gap
    stiffness = _stiffness(coupling, 1 / _safe(g.m, g.m > 0, jnp.inf), u)
    return k_in * p_unit, k_in, coupling, stiffness


def _k_transition(params: RunoutParams, config: RunoutConfig, k_a, k_p, compression):
    """Item 3's smooth coefficient at a compression rate c (1/s) and its slope dk/dc:
    k = k0 + tanh(c / c_ref) (k_p - k0) in compression, (k0 - k_a) in extension."""
    k0 = 1 - jnp.sin(params.internal_friction_rad)
    sgn = jnp.tanh(compression / config.strain_rate_ref)
    k = k0 + jnp.where(sgn > 0, sgn * (k_p - k0), sgn * (k0 - k_a))
    dk_dc = (1 - sgn**2) / config.strain_rate_ref * jnp.where(sgn > 0, k_p - k0, k0 - k_a)
    return k, dk_dc


def _stiffness(coupling, inv_mass, u):
    """lambda = max c_j (1/m_j + 1/m_j+1) over the coupled pairs that move: the explicit
    step's stability number per unit dt (`max_stiffness`)."""
    lam = coupling * (inv_mass[1:] + inv_mass[:-1])
    return jnp.max(jnp.where((u[1:] != 0) | (u[:-1] != 0), lam, 0.0), initial=0.0)


def _link_force_net(f):
    """The net force per carrier from forces f on the links between neighbouring
    carriers (+f on the downslope one, -f on the upslope one; none beyond the ends)."""
    zero = jnp.zeros(1, dtype=f.dtype)
    return jnp.concatenate([zero, f]) - jnp.concatenate([f, zero])


def _log_cosh(x):
    x = jnp.abs(x)
    return x + jnp.log1p(jnp.exp(-2 * x)) - math.log(2.0)


def _k_potential(params: RunoutParams, config: RunoutConfig, k_a, k_p, du, gap, p_unit):
    """Psi(du) = -int_0^du f, the potential of item 3's link force f = k(c) p_unit,
    c = -du / gap (so dPsi/d du = -f, convex in du since f falls with extension):
    Psi = p_unit gap [k0 c + A c_ref ln cosh(c / c_ref)], A = k_p - k0 in compression and
    k0 - k_a in extension (the integral of `_k_transition`'s tanh)."""
    k0 = 1 - jnp.sin(params.internal_friction_rad)
    c = -du / gap
    span = jnp.where(c > 0, k_p - k0, k0 - k_a)
    ref = config.strain_rate_ref
    return p_unit * gap * (k0 * c + span * ref * _log_cosh(c / ref))


ARMIJO_STEPS = (1.0, 0.5, 0.25, 0.125, 0.0625)  # `_newton_steps`' trial step lengths


def _newton_steps(config: RunoutConfig, mass, u, acc, damping, link, potential, dt):
    """The implicit (backward Euler) step of the interslice forces, u* the minimiser of the
    strictly convex

        Phi(v) = 1/2 sum M' (v - u)^2 - dt sum M acc (v - u) + dt sum_j Psi_j(v_j+1 - v_j),

    M' = M (1 + dt D), whose gradient is the step's residual M' (v - u) - dt (M acc + F(v)),
    F the net link force (`link(v) -> (f, coupling)`, `potential(v) -> sum Psi`). Newton
    steps from v = u, each the tridiagonal solve of the linearly implicit step with the
    coupling at the latest v, shortened to the first of `ARMIJO_STEPS` with sufficient
    decrease of Phi (Armijo). `config.implicit_newton` steps; the first one at full length
    is the linearly implicit step. Where a link's k is saturated (|c| >> c_ref) its tangent
    is flat and the full first step can overshoot through the whole transition; the line
    search and the next step put it back (docs/model.md §2 item 6)."""
    scaled = mass * (1 + dt * damping)
    phi = lambda v: (0.5 * jnp.sum(scaled * (v - u) ** 2) - dt * jnp.sum(mass * acc * (v - u))
                     + dt * potential(v))
    trials = jnp.asarray(ARMIJO_STEPS)
    v = u
    for _ in range(config.implicit_newton):
        f, coupling = link(v)
        residual = scaled * (v - u) - dt * (mass * acc + _link_force_net(f))
        d = _implicit_increment(mass, coupling, damping, -residual / (dt * mass), dt)
        phi_trials = jax.vmap(lambda a: phi(v + a * d))(trials)
        ok = phi_trials <= phi(v) + 1e-4 * trials * jnp.dot(residual, d)
        a = trials[jnp.where(jnp.any(ok), jnp.argmax(ok), trials.shape[0] - 1)]
        v = v + a * d
    # The tangent of the implicit step's solution, not of the iterations that found it
    # (the implicit function theorem; docs/model.md §2 item 6): one more Newton system at
    # the last iterate, whose increment is taken out of the values again, so that they
    # are the iterations'. The iterations' own derivative, through their discrete step
    # lengths, blew up on finely graded slices.
    v = jax.lax.stop_gradient(v)
    f, coupling = link(v)
    residual = scaled * (v - u) - dt * (mass * acc + _link_force_net(f))
    d = _implicit_increment(mass, jax.lax.stop_gradient(coupling), damping,
                            -residual / (dt * mass), dt)
    return v + (d - jax.lax.stop_gradient(d))


def _driving_acceleration(params: RunoutParams, config: RunoutConfig, s: RunoutState,
                          g: _Slices, u_if, p_left, p_right, k_in, side):
    """(acc, D): the acceleration of each slice, gravity + `side` (the side forces' share,
    or 0 where the caller treats them itself) + (with `energy_form`) the energy form's term
    (item 4), and D the damping of that term where it damps, which the velocity update
    treats implicitly."""
    acc = GRAVITY * g.sin_t + side
    damping = jnp.zeros(())
    if config.energy_form:
        k_bar = _interface_values(k_in) if s.u.shape[0] > 1 else jnp.ones_like(s.u)
        x_work = deformation_work(p_left, p_right, u_if, s.u, g.m, params.density_kgm3,
                                  g.cos_t, g.h, g.length, g.width, k_bar)
        a_x = x_work / g.m_safe
        c2 = config.energy_speed_mps**2 + config.energy_time_s * jnp.abs(a_x)
        q = s.u**2 + c2
        acc = acc + a_x * s.u / q
        # The term's slope in u is a_x (c^2 - u^2) / q^2, at most 1/tau in size. Where it
        # damps (negative slope) the step is linearly implicit in it, so it never overshoots
        # rest; where it amplifies, the blend keeps the growth below 1 + dt / tau a step.
        damping = jnp.maximum(-a_x * (c2 - s.u**2) / q**2, 0.0)
    return acc, damping


def _basal_resistance(params: RunoutParams, config: RunoutConfig, s: RunoutState, g: _Slices,
                      u_star, dt):
    """Item 5: (u_new, held). Coulomb friction can hold a slice but never reverse it; the
    Voellmy drag is implicit."""
    return _resist(params, config, u_star, _normal_acc(config, g, s.u),
                   _safe(g.h, g.h_ok, 1e-9), dt)


HOLD_NEWTON_STEPS = 12  # `_regularised_speed`'s Newton steps


def _regularised_speed(speed_star, decel_dt, u_h):
    """The speed v >= 0 with v + decel_dt v / sqrt(v^2 + u_h^2) = speed_star: the implicit
    (backward Euler) step of the regularised Coulomb deceleration. Newton steps from the
    exact hold's max(speed_star - decel_dt, 0), which lies at or below the root: the left
    side is increasing and concave in v >= 0, so each step stays below the root and rises
    to it. HOLD_NEWTON_STEPS reach it to rounding from any start (the slowest, just above
    the hold, needs ~10)."""
    v = jnp.maximum(speed_star - decel_dt, 0.0)
    for _ in range(HOLD_NEWTON_STEPS):
        r = jnp.sqrt(v**2 + u_h**2)
        v = v - (v + decel_dt * v / r - speed_star) / (1 + decel_dt * u_h**2 / r**3)
    return v


def _resist(params: RunoutParams, config: RunoutConfig, u_star, normal_acc, depth, dt):
    """(u_new, held) of whatever carries the velocities (slices or blocks) under Coulomb
    friction, then the implicit Voellmy drag; `depth` floored above zero.

    Exact (`hold_speed_mps` = 0): friction can hold but never reverse, |u| <- max(|u*| - dt
    a_c, 0) with a_c = N/m tan(phi_b); a slice is held in the step its trial speed falls
    below dt a_c, a discrete event. Regularised (u_h = `hold_speed_mps` > 0, docs/model.md
    §2 item 5): the deceleration a_c u / sqrt(u^2 + u_h^2), a smooth sign(u) in the manner
    of the regularised friction laws of contact mechanics (Oden & Martins 1985, Comput.
    Methods Appl. Mech. Eng. 52: 527-634), implicit (`_regularised_speed`): a_c away from
    rest, stable at any dt, smooth in u*, and nothing is ever held. On a slope theta below
    the friction angle a mass creeps at u_h r / sqrt(1 - r^2), r = tan(theta) / tan(phi_b),
    instead of stopping."""
    coulomb = normal_acc * jnp.tan(params.basal_friction_rad)
    speed_star = jnp.abs(u_star)
    if config.hold_speed_mps > 0:
        speed = _regularised_speed(speed_star, dt * coulomb, config.hold_speed_mps)
        held = jnp.zeros(speed.shape, dtype=bool)
    else:
        held = speed_star <= dt * coulomb
        speed = jnp.maximum(speed_star - dt * coulomb, 0.0)
    if config.rheology == "voellmy":
        c_turb = GRAVITY / (params.turbulence_ms2 * depth)
        speed = speed / (1 + dt * c_turb * speed)
    return jnp.sign(u_star) * speed, held


def _entrain(path: FlowPath, params: RunoutParams, config: RunoutConfig, s: RunoutState,
             g: _Slices, u_slice, x_move, held, normal_acc, dt, dt_free):
    """Item 6: (bulked volume gained per slice, z_bed, eroded_m3, rate, rate used) once the
    bed under each slice has given up what the law's rate demands of it; `u_slice` the
    slices' velocities at the start of the step, `x_move` the interfaces moved with the new
    ones (the footprint)."""
    fresh = _entrainment_rate(params, config, g.theta, g.h, normal_acc, u_slice,
                              config.entrain_every * dt_free)
    rate = fresh if config.entrain_every == 1 else jnp.where(
        s.steps % config.entrain_every == 0, fresh, s.rate)
    used = jnp.where(~g.h_ok if config.erosion_at_rest else held | ~g.h_ok, 0.0, rate)
    removed, z_bed = _erode(path, config, s.z_bed, x_move, s.x, used / g.cos_t * dt)
    gained = params.bulking_ratio * removed
    return gained, z_bed, s.eroded_m3 + jnp.sum(removed), rate, used


def _gain_momentum(config: RunoutConfig, u, m_old, m_new):
    """Velocities once the masses carrying them grew from m_old to m_new: m u conserved
    (at rest), m u^2 conserved (energy: [5-12] with the mass varying, du = -u dm / (2 m)),
    or unchanged (free)."""
    if config.entrained_momentum == "at_rest":
        return u * m_old / _safe(m_new, m_new > 0)
    if config.entrained_momentum == "energy":
        return u * jnp.sqrt(m_old / _safe(m_new, m_new > 0))
    return u


def _block_masses(m):
    """The N+1 boundary blocks' lumped masses: half of each neighbouring slice's."""
    zero = jnp.zeros(1, dtype=m.dtype)
    return (jnp.concatenate([zero, m]) + jnp.concatenate([m, zero])) / 2


def slice_velocity(config: RunoutConfig, u):
    """The slices' mean velocities from a state's `u`: `u` itself with `scheme="slices"`,
    the mean of each slice's two boundary blocks with `scheme="blocks"`."""
    return (u[1:] + u[:-1]) / 2 if config.scheme == "blocks" else u


def _blocks_momentum(params: RunoutParams, config: RunoutConfig, s: RunoutState, g: _Slices,
                     k_a, k_p, dt):
    """Items 3-5 on the boundary blocks (`scheme="blocks"`, docs/model.md §2a):
    (U_new, held per block, stiffness). Block j, between slices j-1 and j, carries half
    of each one's mass and is pushed by their pressures, M_j dU_j/dt = M_j g sin(theta_j)
    + P_{j-1} - P_j - T_j, P_i = k_i 1/2 gamma cos(theta_i) h_i^2 W_i the slice's own side
    force, with k_i from the slice's compression rate -(U_{i+1} - U_i) / l_i (item 3's
    transition, implicit in the same tridiagonal solve); P = 0 beyond the end blocks."""
    mass = _block_masses(g.m)
    p_unit = _own_side_pressure(params, g)

    def link(u):  # (the slices' side forces, their coupling) at block velocities u
        if config.earth_pressure == "isotropic":  # P does not depend on U: nothing implicit
            return p_unit, jnp.zeros(0)
        k, dk_dc = _k_transition(params, config, k_a, k_p, -(u[1:] - u[:-1]) / g.length)
        return k * p_unit, p_unit * dk_dc / g.length

    p, coupling = link(s.u)
    acc = GRAVITY * g.sin_if
    isotropic = config.earth_pressure == "isotropic"
    stiffness = jnp.zeros(()) if isotropic else _stiffness(coupling, 1 / mass, s.u)
    if config.implicit_newton and not isotropic:
        potential = lambda u: jnp.sum(_k_potential(params, config, k_a, k_p, u[1:] - u[:-1],
                                                   g.length, p_unit))
        u_star = _newton_steps(config, mass, s.u, acc, jnp.zeros(()), link, potential, dt)
    else:  # the linearly implicit step (item 6)
        u_star = s.u + _implicit_increment(mass, coupling, jnp.zeros(()),
                                           acc + _link_force_net(p) / mass, dt)
    normal = GRAVITY * g.cos_if
    if config.curvature:  # kappa_j = -(theta_j - theta_{j-1}) / gap between slice centres
        bend = (g.theta[1:] - g.theta[:-1]) / ((g.length[1:] + g.length[:-1]) / 2)
        zero = jnp.zeros(1, dtype=bend.dtype)
        bend = jnp.concatenate([zero, bend, zero])
        normal = jnp.maximum(normal - bend * s.u**2, 0.0)
    u_new, held = _resist(params, config, u_star, normal,
                          jnp.maximum(_interface_values(g.h), 1e-9), dt)
    return u_new, held, stiffness


def _slices_momentum(params: RunoutParams, config: RunoutConfig, s: RunoutState, g: _Slices,
                     k_a, k_p, dt):
    """Items 2-6 on the slices (`scheme="slices"`): (u_new, held per slice, stiffness). The
    velocity update is linearly implicit in the interslice coupling and the energy term's
    damping, or solved by `_newton_steps` with `implicit_newton`."""
    u_if = _slice_interfaces(config, s.u, g.m, g.length)  # item 2
    p_in, k_in, coupling, stiffness = _interslice_pressure(params, config, s.u, g, k_a, k_p)
    zero = jnp.zeros(1, dtype=p_in.dtype)  # P = 0 at the free ends
    p_left, p_right = jnp.concatenate([zero, p_in]), jnp.concatenate([p_in, zero])
    newton = config.implicit_newton and coupling.shape[0] > 0
    side = 0.0 if newton else (p_left - p_right) / g.m_safe
    shift = (_odd_even_shift(params, config, g, k_in, k_p, p_left - p_right, u_if)
             if config.odd_even_damping > 0 and s.u.shape[0] > 1 else None)
    acc, damping = _driving_acceleration(params, config, s, g, u_if, p_left, p_right, k_in,
                                         side)
    if newton:
        gap = (g.length[1:] + g.length[:-1]) / 2
        p_unit = p_in / k_in

        def link(u):  # (the inner interfaces' pressures, their coupling) at velocities u
            p, _, c, _ = _interslice_pressure(params, config, u, g, k_a, k_p)
            return p, c

        potential = lambda u: jnp.sum(_k_potential(params, config, k_a, k_p, u[1:] - u[:-1],
                                                   gap, p_unit))
        u_star = _newton_steps(config, g.m_safe, s.u, acc, damping, link, potential, dt)
    else:  # the linearly implicit step (item 6)
        u_star = s.u + _implicit_increment(g.m_safe, coupling, damping, acc, dt)
    u_new, held = _basal_resistance(params, config, s, g, u_star, dt)
    return u_new, held, stiffness, shift


def _odd_even_shift(params: RunoutParams, config: RunoutConfig, g: _Slices, k_in, k_p,
                    side_force, u_if):
    """The inner interfaces' velocity correction of `odd_even_damping` = beta
    (docs/model.md §2c), a momentum interpolation after Rhie & Chow (1983, AIAA J. 21:
    1525-1532): dU_f = tau_f (a_f - abar_f) with
    a_f = k_f (P_i - P_i+1) / M_f, the acceleration the two slices' own side forces
        P_i = 1/2 gamma cos(theta_i) h_i^2 W_i would give a block of their mean mass M_f at
        the interface (as on DAN's boundary blocks, §2a),
    abar_f the mean of the two slices' accelerations from their side forces (item 4), and
    tau_f = beta l_f / c_f, l_f the distance between the slice centres and
    c_f = sqrt(k_p g cos(theta_f) hbar_f) the pressure-wave speed of the time step; dU_f is
    saturated smoothly (tanh) at beta w_i w_i+1 / (w_i + w_i+1), below the slower
    neighbour's wave speed w. For a smooth profile
    a_f - abar_f is O(l^2) (the third derivative of P); an odd-even depth mode, which the
    mean interface depths of item 3 do not see, gets a_f alone and decays at the rate
    4 beta c / l. Zero at the free ends, and tapered to zero at rest as the entrainment
    rate is, by U^2 / (U^2 + u_e^2) with U the interface's velocity (item 2) at the start
    of the step: a deposit held by friction is not smoothed. The slices' velocities (and
    so their momentum) are not changed: only where their interfaces move."""
    cos_if = g.cos_if[1:-1]
    h_in = (g.h[1:] + g.h[:-1]) / 2
    gap = (g.length[1:] + g.length[:-1]) / 2
    m_f = (g.m[1:] + g.m[:-1]) / 2
    wave = _wave_speed(k_p, cos_if, h_in)
    p_own = _own_side_pressure(params, g)
    a_face = k_in * (p_own[:-1] - p_own[1:]) / _safe(m_f, m_f > 0)
    a_cells = side_force / g.m_safe
    a_mean = (a_cells[1:] + a_cells[:-1]) / 2
    taper = u_if[1:-1]**2 / (u_if[1:-1]**2 + config.energy_speed_mps**2)
    raw = jnp.where(m_f > 0, taper * gap / wave * (a_face - a_mean), 0.0)
    # saturated at cap <= the slower neighbour's wave speed (the CFL step's), so that in
    # one step no interface moves more than beta C of either slice's length
    w = _wave_speed(k_p, g.cos_t, g.h)
    cap = w[1:] * w[:-1] / (w[1:] + w[:-1])
    shift = config.odd_even_damping * cap * jnp.tanh(raw / cap)
    zero = jnp.zeros(1, dtype=shift.dtype)
    return jnp.concatenate([zero, shift, zero])


def _stop_bookkeeping(config: RunoutConfig, s: RunoutState, t_new, kinetic, held) -> dict:
    """The stop criterion's fields of the new state (module docstring): static equilibrium
    (every slice or block `held`), or the kinetic energy below `stop_kinetic_fraction` of
    its peak for `stop_hold_s`; `t_stop` when either first held."""
    peak = jnp.maximum(s.peak_kinetic_j, kinetic)
    quiet = (kinetic <= config.stop_kinetic_fraction * peak) & (peak > 0)
    quiet_since = jnp.where(quiet, jnp.minimum(s.quiet_since, s.t), jnp.inf)
    held_all = jnp.all(held) & (s.t > 0)
    settled = t_new - quiet_since >= config.stop_hold_s
    t_stop = jnp.where(s.stopped, s.t_stop,
                       jnp.where(held_all, s.t, jnp.where(settled, quiet_since, t_new)))
    return dict(stopped=s.stopped | held_all | settled, t_stop=t_stop, peak_kinetic_j=peak,
                quiet_since=quiet_since, held_all=held_all)


def step(path: FlowPath, params: RunoutParams, config: RunoutConfig, s: RunoutState,
         t_target=None) -> RunoutState:
    """One time step (module docstring, items 1-7), at most up to `t_target` (default
    `t_end_s`). No-op at the target, and once `s.held_all` where the configuration freezes
    a mass at rest (`RunoutConfig.freezes_at_rest`)."""
    rho = params.density_kgm3
    t_target = config.t_end_s if t_target is None else jnp.minimum(t_target, config.t_end_s)
    g = _slices(path, params, config, s)
    k_a, k_p = earth_pressure_coefficients(params.internal_friction_rad, params.basal_friction_rad,
                                           config.earth_pressure)
    u_slice = slice_velocity(config, s.u)
    speed = (jnp.maximum(jnp.abs(s.u[1:]), jnp.abs(s.u[:-1])) if config.scheme == "blocks"
             else jnp.abs(s.u))
    dt, dt_free, dt_cfl, lands = _time_step(config, s, g, speed, k_p, t_target)

    if config.scheme == "blocks":
        u_new, held_block, stiffness = _blocks_momentum(params, config, s, g, k_a, k_p, dt)
        shift = None
        held = held_block[1:] & held_block[:-1]
        at_interfaces = lambda u, m: u  # the blocks' velocities move the interfaces
        carriers = _block_masses  # what carries the momentum
    else:
        u_new, held, stiffness, shift = _slices_momentum(params, config, s, g, k_a, k_p, dt)
        held_block = held
        at_interfaces = lambda u, m: _slice_interfaces(config, u, m, g.length)
        carriers = lambda m: m

    def moving(u, m):  # the interfaces' velocities (item 7), with the odd-even shift if on
        return at_interfaces(u, m) if shift is None else at_interfaces(u, m) + shift

    volume, z_bed, eroded, rate, used = s.volume, s.z_bed, s.eroded_m3, s.rate, s.rate
    if params.law is not None:
        normal_acc = _normal_acc(config, g, u_slice)
        x_move = s.x + dt * moving(u_new, g.m) * g.cos_if
        gained, z_bed, eroded, rate, used = _entrain(path, params, config, s, g, u_slice, x_move,
                                                     held, normal_acc, dt, dt_free)
        volume = s.volume + gained
        u_new = _gain_momentum(config, u_new, carriers(g.m), carriers(rho * volume))
    x_new = s.x + dt * moving(u_new, rho * volume) * g.cos_if  # item 7

    t_new = jnp.where(lands, t_target, s.t + dt)
    kinetic = 0.5 * jnp.sum(carriers(rho * volume) * u_new**2)
    new = RunoutState(
        x=x_new, u=u_new, volume=volume, z_bed=z_bed, t=t_new, eroded_m3=eroded, rate=rate,
        **_stop_bookkeeping(config, s, t_new, kinetic, held_block),
        max_front_speed=jnp.maximum(s.max_front_speed, jnp.abs(u_new[-1])),
        max_rate=jnp.maximum(s.max_rate, jnp.max(used)),
        max_height=jnp.maximum(s.max_height, jnp.max(g.h)),
        dt=dt, min_dt=jnp.minimum(s.min_dt, dt_free),
        max_stiffness=jnp.maximum(s.max_stiffness, jax.lax.stop_gradient(dt * stiffness)),
        steps=s.steps + 1, cfl_sum=s.cfl_sum + jax.lax.stop_gradient(dt / dt_cfl),
        peaks=None if s.peaks is None else _update_peaks(path, config, s.peaks, s.x, g.h,
                                                           u_slice, used, s.t),
    )
    # Freeze in static equilibrium (then nothing moves anyway, unless the bed under the
    # mass erodes: `freezes_at_rest`) or at the target. A quiet mass may still creep and
    # erode; `simulate` stops stepping it only with `end_at_stop`.
    frozen = (s.held_all & config.freezes_at_rest) | (dt <= 0)
    return jax.tree.map(lambda a, b_: jnp.where(frozen, a, b_), s, new)


def packed_step(path: FlowPath, params: RunoutParams, config: RunoutConfig, carry, like,
                t_target=None):
    """`step` on a `_packed` carry, as `simulate`'s loops take it (`like`: a state of the
    run, for the scalars' dtypes); returns the new carry."""
    return _packed(step(path, params, config, _unpacked(carry, like), t_target))


@jax.custom_jvp
def _interface_values_mw(u, m):
    """Interface velocities: mass-weighted means inside, the end slices' at the ends."""
    pairs = m[1:] + m[:-1]
    return jnp.concatenate([u[:1], (m[1:] * u[1:] + m[:-1] * u[:-1]) / _safe(pairs, pairs > 0),
                            u[-1:]])


@_interface_values_mw.defjvp
def _interface_values_mw_jvp(primals, tangents):
    """Its derivative, with the neighbours' sums of the tangents taken by `_pair_sums`.

    XLA fuses the slices' new velocities and masses, and their tangents, into the kernels
    that read them, and a kernel that reads them at two shifts computes them twice: nothing
    measurable in the primal, but 10-30 % of the step with three tangents. `_pair_sums`
    puts each sum's operand in memory once (docs/benchmarks.md, "What a step costs"); the
    primal keeps the plain formula, whose program has no extra kernels."""
    u, m = primals
    du, dm = tangents
    out = _interface_values_mw(u, m)
    pairs = m[1:] + m[:-1]
    d_inner = ((_pair_sums(m * du + u * dm) - out[1:-1] * _pair_sums(dm))
               / _safe(pairs, pairs > 0))
    return out, jnp.concatenate([du[:1], d_inner, du[-1:]])


def _pair_sums(a):
    """a[1:] + a[:-1] as XLA's reduce-window, which its CPU backend does not fuse with the
    kernels around it: `a` is computed once into memory."""
    return jax.lax.reduce_window(a, 0.0, jax.lax.add, (2,), (1,), "VALID")


def _slice_interfaces(config: RunoutConfig, u, m, length):
    """The slices' interface velocities (item 2): `_interface_values_mw`, with the free
    ends' from `_extrapolated_rear` where `extrapolated_ends` says so."""
    u_if = _interface_values_mw(u, m)
    if config.extrapolated_ends == "none" or u.shape[0] < 2:
        return u_if
    u_if = u_if.at[0].set(_extrapolated_rear(u[0], u[1], length[0], length[1]))
    if config.extrapolated_ends == "both":  # the front is the rear of the mirrored mass
        u_if = u_if.at[-1].set(-_extrapolated_rear(-u[-1], -u[-2], length[-1], length[-2]))
    return u_if


def _extrapolated_rear(u0, u1, l0, l1):
    """The rear end's velocity of `extrapolated_ends` (docs/model.md §2 item 2): the line
    through the two rear slices' velocities at their centres, at the rear interface, where
    that stretches the rear slice (u1 > u0); it stops at zero rather than turn back, so a
    slice at rest keeps its end still. Otherwise the rear slice's own velocity."""
    rear = u0 - l0 / (l0 + l1) * jnp.maximum(u1 - u0, 0.0)
    return jnp.where(u0 < 0, rear, jnp.maximum(rear, 0.0))


def _cell_means(q, values, n_cells: int):
    """Cell means, on `n_cells` unit cells [j, j + 1), of the piecewise-constant function
    equal to values[i] on [q[i], q[i+1]) and zero outside (`q` increasing, in cell units).

    Written as a sum of steps at the knots, v(q) = sum_k c_k H(q - q_k) with
    c = diff([0, values, 0]): the integral over cell j is A_j + sum over the knots inside it
    of c_k (j + 1 - q_k), A_j = the sum of c_k left of the cell. Only the knots are placed
    (index arithmetic) and scattered: O(N + cells). Exactly zero outside [q[0], q[-1]] (the
    step count there is 0 or N+1)."""
    n_edges = n_cells + 1
    c = jnp.diff(jnp.concatenate([jnp.zeros(1), values, jnp.zeros(1)]))
    # m_k: the first edge right of q_k (searchsorted side="right")
    m = jnp.clip(jnp.floor(q) + 1, 0, n_edges).astype(jnp.int32)
    right = jnp.clip(m, 0, n_edges - 1)
    # both sums in one scatter (slot n_edges: right of all knots)
    both = jnp.zeros((n_edges + 1, 2)).at[m].add(jnp.stack([c * (right - q), c], axis=-1))
    inside = both[1:n_edges, 0]  # knots in cell j -> slot j + 1
    steps = jnp.cumsum(both[:, 1])[:n_edges - 1]  # c_k with m_k <= j
    j = jnp.arange(n_cells)
    # left of every knot, or right of every knot. (min / max rather than m[0] / m[-1]: a
    # reduction is computed once, where XLA would recompute an indexed scalar per cell.)
    outside = (j < jnp.min(m)) | (j >= jnp.max(m))
    return jnp.where(outside & (inside == 0), 0.0, steps) + inside


def bed_windows(config: RunoutConfig, n_cells: int) -> tuple[int, ...]:
    """The window sizes (cells) the erosion bookkeeping chooses from: `bed_window_cells`,
    four times that, ... while below `n_cells`, then the whole bed."""
    sizes, k = [], config.bed_window_cells
    while 0 < k < n_cells:
        sizes.append(k)
        k *= 4
    return (*sizes, n_cells)


def _under_mass(path: FlowPath, config: RunoutConfig, x, update, cells):
    """`update(q, window, cells)` on the cells under the footprint of the interfaces `x`
    only: on the smallest window of `bed_windows` that holds it, placed at its first cell
    (`lax.switch`: one branch runs). `update` gets q, x in the window's cell units;
    `window(a)`, a per-cell array's part in it; and `cells`' part, a pytree of per-cell
    arrays; it returns (anything, the part changed). Returns (that, `cells` with its part
    replaced): the whole bed's result wherever the update leaves the cells outside the
    footprint as they are."""
    n = path.z0.shape[0]
    q = _cell_coordinate(path, x)
    sizes = bed_windows(config, n)
    first = jnp.floor(jnp.min(q)).astype(jnp.int32)
    last = jnp.floor(jnp.max(q)).astype(jnp.int32)
    starts = [jnp.clip(first, 0, n - k) for k in sizes]

    def branch(k, start):
        def run(cells):
            if k == n:
                return update(q, lambda a: a, cells)
            window = lambda a: jax.lax.dynamic_slice(a, (start,), (k,))
            out, part = update(q - start, window, jax.tree.map(window, cells))
            put = lambda a, w: jax.lax.dynamic_update_slice(a, w, (start,))
            return out, jax.tree.map(put, cells, part)
        return run

    branches = [branch(k, start) for k, start in zip(sizes, starts)]
    if len(branches) == 1:
        return branches[0](cells)
    # a window holds the footprint if it reaches its last cell (or the bed's end); the
    # whole bed always does
    fits = jnp.stack([(last < start + k) | (start + k == n) for k, start in zip(sizes, starts)])
    return jax.lax.switch(jnp.argmax(fits), branches, cells)


def _erode(path: FlowPath, config: RunoutConfig, z_bed, x_new, x_old, depth):
    """Lower the bed under each slice by `depth` (vertical, m), limited by the layer.

    A slice that moves further than its width b in the step (displacement s > b) erodes
    the volume s E dt of thesis Fig. 5-3 (ii); jaxflow spreads it over the slice's base (depth
    scaled by s / b) rather than over the swept strip, so that footprints never overlap and
    the bookkeeping is O(slices + cells under the mass) (`_under_mass`): cumulative
    integrals, exact on piecewise-constant cells. Returns (bed volume removed per slice
    (m^3), new bed); what the bed loses, the slices receive.
    """
    b = jnp.maximum(x_new[1:] - x_new[:-1], 1e-12)
    disp = jnp.abs((x_new[1:] + x_new[:-1]) - (x_old[1:] + x_old[:-1])) / 2
    depth = depth * jnp.maximum(b, disp) / b

    def update(q, window, z):
        k = z.shape[0]
        width = window(path.width_m) if path.variable_width else path.width_m
        cell_demand = _cell_means(q, depth, k)
        # clipped at 0 as well: interfaces that cross give negative demands, which would
        # otherwise raise the bed (and then feed it to the flow without bound)
        taken = jnp.clip(cell_demand, 0.0, jnp.maximum(z - window(path.z_rigid), 0.0))
        share = jnp.where(cell_demand > 0, taken / _safe(cell_demand, cell_demand > 0), 0.0)
        # G(x) = int share W dx, linear inside each cell; slice i receives depth_i * dG.
        g_edges = jnp.concatenate([jnp.zeros(1), jnp.cumsum(share * width * window(path.dx))])
        return depth * jnp.diff(_lerp_uniform(q, g_edges, 0.0, float(k))), z - taken

    return _under_mass(path, config, x_new, update, z_bed)


class RunoutResult(eqx.Module):
    """A run: the saved states on the coarse time grid plus whole-run figures. The saved
    series are NumPy arrays where `simulate_chunked` joined them on the host."""

    t: Float[Saved, " saves"]
    x: Float[Saved, "saves n_if"]  # n + 1 interfaces
    u: Float[Saved, "saves nu"]  # per slice, or per block (`RunoutState.u`)
    volume: Float[Saved, "saves n"]
    height: Float[Saved, "saves n"]
    rate: Float[Saved, "saves n"]
    z_bed: Float[Saved, "saves cells"]
    final: RunoutState
    initial: RunoutState
    path: FlowPath
    t_end_s: Float[Saved, ""]  # the time the run was asked to reach
    freezes_at_rest: bool = eqx.field(static=True, default=True)  # `RunoutConfig`'s
    freezes_when_stopped: bool = eqx.field(static=True, default=False)  # `RunoutConfig`'s

    # --- whole-run figures ---------------------------------------------------------
    @property
    def runout_distance_m(self):
        """Horizontal travel of the front."""
        return self.final.x[-1] - self.initial.x[-1]

    @property
    def final_volume_m3(self):
        return jnp.sum(self.final.volume)

    @property
    def initial_volume_m3(self):
        return jnp.sum(self.initial.volume)

    @property
    def entrained_volume_m3(self):
        """Bulked volume gained from the bed."""
        return self.final_volume_m3 - self.initial_volume_m3

    @property
    def max_front_velocity_mps(self):
        return self.final.max_front_speed

    @property
    def max_entrainment_rate_mps(self):
        return self.final.max_rate

    @property
    def max_flow_height_m(self):
        return self.final.max_height

    @property
    def duration_s(self):
        return self.final.t_stop

    @property
    def stopped(self):
        return self.final.stopped

    @property
    def ran_out_of_steps(self):
        """The step budget ended the run before its end time and before the mass was
        frozen (raise `max_steps`, or `numerics.max_steps` in a scene)."""
        done = self.final.held_all if self.freezes_at_rest else False
        done = done | (self.final.stopped if self.freezes_when_stopped else False)
        return ~done & (self.final.t < self.t_end_s)

    @property
    def steps_taken(self):
        return self.final.steps

    @property
    def cfl_efficiency(self):
        """Mean over steps of dt / dt_cfl: 1 where every step is the criterion's."""
        return self.final.cfl_sum / jnp.maximum(self.final.steps, 1)

    @property
    def reached_end(self):
        return self.final.x[-1] >= self.path.x_edges[-1]

    @property
    def slices_crossed(self):
        """An interface reached or overtook its neighbour (a slice of no or negative
        length) at a saved time or at the end. Then depths, pressures and the erosion
        bookkeeping of the slices involved have no meaning, and the run's outputs are void.
        Checked on the saved states, so that a step pays nothing for it."""
        return jnp.any(jnp.diff(self.x, axis=-1) <= 0) | jnp.any(jnp.diff(self.final.x) <= 0)

    def mass_balance_error(self, bulking_ratio):
        """(final - initial - bulking * removed) / final: zero up to rounding."""
        return (self.final_volume_m3 - self.initial_volume_m3
                - bulking_ratio * self.final.eroded_m3) / self.final_volume_m3

    @property
    def erosion_depth_m(self):
        """Vertical erosion depth per bed cell at the end."""
        return self.path.z0 - self.final.z_bed

    @property
    def max_erosion_depth_m(self):
        return jnp.max(self.erosion_depth_m)

    @property
    def deposit_thickness_m(self):
        """Per bed cell at the end: the slope-normal depth of the slice above the cell's
        centre (zero where none is)."""
        i, on = slice_over_cells(self.path, self.final.x)
        return jnp.where(on, self.height[-1][i], 0.0)  # the last save is the final state

    @property
    def max_deposit_thickness_m(self):
        return jnp.max(self.deposit_thickness_m)

    # --- time series -------------------------------------------------------------------
    @property
    def front_x(self):
        return self.x[:, -1]

    @property
    def tail_x(self):
        return self.x[:, 0]

    @property
    def front_velocity(self):
        return self.u[:, -1]

    @property
    def total_volume(self):
        return jnp.sum(self.volume, axis=1)

    def front_speed_at(self, x_station):
        """The front's speed when it first reaches x_station, linear between saves: on the
        running maximum of the front's position, so a front that oscillates (or stops short
        of the station) is read where it first got there. The one definition the summary
        and the calibration residuals share."""
        reach = jax.lax.cummax(self.front_x)
        return jnp.interp(x_station, reach, jnp.abs(self.front_velocity))


def initial_state(path: FlowPath, x_interfaces, volumes_m3, velocity_mps=0.0) -> RunoutState:
    """Slices between `x_interfaces` (N+1, increasing) of `volumes_m3`, moving at
    `velocity_mps` along the base (default: at rest)."""
    _check_slices(path, x_interfaces, volumes_m3, velocity_mps)
    x = jnp.asarray(x_interfaces, dtype=float)
    v = jnp.asarray(volumes_m3, dtype=float)
    zero = jnp.zeros((), dtype=x.dtype)
    return RunoutState(
        x=x, u=jnp.broadcast_to(jnp.asarray(velocity_mps, dtype=float), v.shape), volume=v, z_bed=path.z0, t=zero, stopped=jnp.asarray(False),
        eroded_m3=zero, rate=jnp.zeros_like(v), max_front_speed=zero, max_rate=zero,
        max_height=zero, t_stop=zero, dt=zero, min_dt=jnp.asarray(jnp.inf, dtype=x.dtype),
        max_stiffness=zero,
        peak_kinetic_j=zero, quiet_since=jnp.asarray(jnp.inf, dtype=x.dtype),
        held_all=jnp.asarray(False), steps=jnp.zeros((), dtype=jnp.int32), cfl_sum=zero)


def _check_slices(path: FlowPath, x_interfaces, volumes_m3, velocity_mps) -> None:
    """`initial_state`'s arguments, where they are concrete: the interfaces finite, one
    more than the volumes, strictly increasing and on the path; the volumes > 0."""
    check.finite("x_interfaces", x_interfaces)
    check.positive("volumes_m3", volumes_m3)
    check.finite("velocity_mps", velocity_mps)
    x, v = check.concrete(x_interfaces), check.concrete(volumes_m3)
    if x is None or v is None:
        return
    if x.ndim != 1 or v.ndim != 1 or x.shape[0] != v.shape[0] + 1:
        raise ValueError(f"x_interfaces must hold one more value than volumes_m3 (both 1D), "
                         f"got shapes {x.shape} and {v.shape}")
    check.increasing("x_interfaces", x)
    edges = check.concrete(path.x_edges)
    if edges is not None and (x[0] < edges[0] or x[-1] > edges[-1]):
        raise ValueError(f"the slices [{x[0]:g}, {x[-1]:g}] m lie outside the path "
                         f"[{edges[0]:g}, {edges[-1]:g}] m")


def for_scheme(config: RunoutConfig, s: RunoutState) -> RunoutState:
    """The state with its velocities where `config.scheme` carries them: a state of slice
    velocities (as `initial_state` builds) given to the boundary blocks takes their
    mass-weighted means at the inner interfaces and the end slices' at the ends."""
    if config.scheme == "blocks" and s.u.shape == s.volume.shape:
        return dataclasses.replace(s, u=_interface_values_mw(s.u, s.volume))
    if config.scheme == "slices" and s.u.shape != s.volume.shape:
        raise ValueError(f"a state with {s.u.shape[0]} velocities for {s.volume.shape[0]} "
                         "slices is a boundary-block state: run it with scheme='blocks'")
    return s


def uniform_source(path: FlowPath, x_start_m, x_end_m, volume_m3, n_slices: int,
                   end_fraction: float = 0.0, graded_ends: str = "both") -> RunoutState:
    """A uniform-depth mass on [x_start_m, x_end_m] in `n_slices` slices: of equal volume
    (`end_fraction` 0, the default), or graded (`graded_fractions`) so that each graded end
    slice holds `end_fraction` of the volume. Each slice's horizontal width is its share of
    the source's."""
    check.positive("volume_m3", volume_m3)
    start, end = check.concrete(x_start_m), check.concrete(x_end_m)
    if start is not None and end is not None and not np.all(end > start):
        raise ValueError(f"x_end_m must exceed x_start_m, got {x_end_m!r} and {x_start_m!r}")
    share = graded_fractions(n_slices, end_fraction, graded_ends)
    x = x_start_m + (x_end_m - x_start_m) * jnp.asarray(share_edges(share))
    return initial_state(path, x, volume_m3 * jnp.asarray(share))


def share_edges(share: np.ndarray) -> np.ndarray:
    """The n + 1 interfaces on [0, 1] of slices holding `share` (cumulative, ending at 1)."""
    edges = np.concatenate([[0.0], np.cumsum(share)])
    edges[-1] = 1.0
    return edges


GRADED_ENDS = ("both", "rear")  # `graded_fractions`' ends


def graded_fractions(n_slices: int, end_fraction: float = 0.0,
                     ends: str = "both") -> np.ndarray:
    """Each slice's share of a source, growing geometrically by a common ratio r from both
    ends towards the middle (share_i ~ r^min(i, n-1-i)), r chosen so that an end slice holds
    `end_fraction`; 0 (or 1/n) gives equal shares. With `ends` = "rear" only the rear
    (upslope, slice 0) is graded: the shares grow from it to the middle and stay equal from
    there to the front (share_i ~ r^min(i, n // 2)). Small end slices resolve the thin,
    fast fronts that equal slices lag behind and the thin tail whose erosion equal slices
    miss (docs/model.md §2b). A static choice of the discretisation, not differentiated."""
    n = int(n_slices)
    if n < 1:
        raise ValueError(f"n_slices must be >= 1, got {n_slices}")
    if ends not in GRADED_ENDS:
        raise ValueError(f"graded_ends must be one of {GRADED_ENDS}, got {ends!r}")
    if end_fraction == 0.0:
        return np.full(n, 1.0 / n)
    if not 0.0 < end_fraction <= 1.0 / n:
        raise ValueError(f"end_fraction must lie in (0, 1/n_slices] = (0, {1.0 / n:.4g}] "
                         f"(0: equal slices), got {end_fraction!r}")
    if end_fraction == 1.0 / n:
        return np.full(n, 1.0 / n)
    if n <= 2:  # one or two slices are all ends
        raise ValueError(f"end_fraction: {n} slices cannot be graded (give 0)")
    rank = np.minimum(np.arange(n), np.arange(n)[::-1] if ends == "both" else n // 2)
    end_share = lambda r: 1.0 / np.sum(r**rank)  # w_0 / sum(w) with w_0 = r^0 = 1
    lo, hi = 1.0, 2.0
    while end_share(hi) > end_fraction:
        lo, hi = hi, 2 * hi
    for _ in range(200):  # bisection: the end share falls as r grows
        r = (lo + hi) / 2
        lo, hi = (r, hi) if end_share(r) > end_fraction else (lo, r)
    w = ((lo + hi) / 2) ** rank
    return w / w.sum()


def depth_source(path: FlowPath, x_interfaces, depth_m) -> RunoutState:
    """Slices between `x_interfaces` with slope-normal depths `depth_m` (one per slice)."""
    x = jnp.asarray(x_interfaces, dtype=float)
    _, length, _, xc = slice_geometry(path, path.z0, x)
    return initial_state(path, x, jnp.asarray(depth_m) * length * width_at(path, xc))


def flow_depth(config: RunoutConfig, volume, width, length, dx):
    """A slice's flow depth: its volume over its base, V / (W l), slope-normal (the
    default), or over its horizontal extent, V / (W dx), as [5-14] is written with the
    interfaces' horizontal positions (`flow_depth="horizontal"`: the slope-normal depth
    / cos(theta); docs/model.md §2 item 1). Every use of the depth (pressure, wave speed,
    basal stress, outputs) takes this one."""
    return volume / (width * (dx if config.flow_depth == "horizontal" else length))


def _height(path, s: RunoutState, config: RunoutConfig):
    _, length, dx, xc = slice_geometry(path, s.z_bed, s.x)
    return flow_depth(config, s.volume, width_at(path, xc), length, dx)


def prepare(path: FlowPath, params: RunoutParams) -> RunoutParams:
    """The parameters as one run evaluates them: the entrainment law prepared once for the
    path (the rolling law's rate table). Idempotent; `simulate` calls it itself."""
    if params.law is None or not params.law.needs_preparing:
        return params
    return eqx.tree_at(lambda p: p.law, params, _prepare_law(params.law, _max_slope(path)))


# The law prepared in a program of its own, keyed by the law and the slope range only (not
# the path's shape): called outside a trace, every scene with the same law shares it;
# inside one (`simulate`), it is part of the traced program.
_prepare_law = eqx.filter_jit(lambda law, slope_max_rad: law.prepare(slope_max_rad))


# Small figures read outside a trace, each as one program (op by op, every operation in
# them would be compiled on its own in every process).
_max_slope = quick_jit(lambda path: path.max_slope_rad())
_ran_out_of_steps = quick_jit(lambda result: result.ran_out_of_steps)
_empty_peaks = quick_jit(CellPeaks.empty)


@eqx.filter_jit
def simulate(path: FlowPath, state0: RunoutState, params: RunoutParams, config: RunoutConfig,
             t_stop=None) -> RunoutResult:
    """Advance from `state0` to `t_stop` (default `config.t_end_s`), saving the state at
    `config.n_saves` equal intervals.

    The time step is set by physics (`step`: the CFL criterion, dt_max, and each save's
    time, which steps land on exactly). Each save interval has a budget of
    `config.groups_per_save` groups of GROUP_STEPS steps (`config.max_steps` in all); a
    group, and inside it a step, runs only while the interval's time is not reached and the
    mass is not frozen (in static equilibrium, `RunoutConfig.freezes_at_rest`, or once
    stopped, `RunoutConfig.freezes_when_stopped`; `lax.cond`: skipped work costs a branch,
    and reverse mode still works). A save interval that runs out of budget leaves the rest to the next
    ones (their times are absolute); a run that ends short of `t_stop` says so
    (`RunoutResult.ran_out_of_steps`). Under `vmap` the branches become selects and the
    whole budget is computed: map over parameter sets with a loop where speed matters.
    Groups are `jax.checkpoint`ed (reverse mode stores one state per group)."""
    params = prepare(path, params)
    state0 = for_scheme(config, state0)
    if config.track_peaks and state0.peaks is None:
        state0 = dataclasses.replace(state0, peaks=CellPeaks.empty(path))
    t0 = state0.t
    t_stop = jnp.asarray(config.t_end_s if t_stop is None else t_stop, dtype=t0.dtype)

    # the loops carry the state `_packed`
    unpacked = lambda c: _unpacked(c, state0)
    frozen = lambda s: ((s.held_all & config.freezes_at_rest)
                        | (s.stopped & config.freezes_when_stopped))

    def live(c, target):
        s = unpacked(c)
        return (s.t < target) & ~frozen(s)

    def one(c, target):
        return jax.lax.cond(live(c, target), lambda c: packed_step(path, params, config, c,
                                                                   state0, target),
                            lambda c: c, c), None

    def group(c, target):
        return jax.lax.scan(lambda c, _: one(c, target), c, None, length=GROUP_STEPS)[0]

    if config.checkpoint:
        group = jax.checkpoint(group)

    def save(c, i):
        target = jnp.minimum(t0 + (t_stop - t0) * (i + 1) / config.n_saves, config.t_end_s)

        def maybe_group(c, _):
            return jax.lax.cond(live(c, target), group, lambda c, _: c, c, target), None

        c, _ = jax.lax.scan(maybe_group, c, None, length=config.groups_per_save)
        s = unpacked(c)
        return c, (s.t, s.x, s.u, s.volume, _height(path, s, config), s.rate, s.z_bed)

    last, (t, x, u, vol, h, rate, z) = jax.lax.scan(save, _packed(state0),
                                                    jnp.arange(config.n_saves))
    final = unpacked(last)
    if final.peaks is not None:  # a step folds in the state it starts from: add the last
        final = dataclasses.replace(final, peaks=_update_peaks(
            path, config, final.peaks, final.x, _height(path, final, config),
            slice_velocity(config, final.u), jnp.zeros_like(final.volume), final.t))
    return RunoutResult(t=t, x=x, u=u, volume=vol, height=h, rate=rate, z_bed=z, final=final,
                        initial=state0, path=path, t_end_s=t_stop,
                        freezes_at_rest=config.freezes_at_rest,
                        freezes_when_stopped=config.freezes_when_stopped)


def _chunked_inputs(path: FlowPath, state0: RunoutState, params: RunoutParams,
                    config: RunoutConfig, n_chunks: int):
    """(configuration, first state, parameters) of `simulate_chunked`'s calls: n_saves /
    n_chunks saves each, the rate table built once, every chunk with the same state type."""
    per = max(1, config.n_saves // n_chunks)
    chunk_cfg = dataclasses.replace(config, n_saves=per,
                                    max_steps=config.groups_per_save * GROUP_STEPS * per)
    state0 = for_scheme(config, state0)
    if config.track_peaks and state0.peaks is None:
        state0 = dataclasses.replace(state0, peaks=_empty_peaks(path))
    return chunk_cfg, state0, prepare(path, params)


def simulate_chunked_ahead(path: FlowPath, state0: RunoutState, params: RunoutParams,
                           config: RunoutConfig, n_chunks: int, store) -> None:
    """Start loading or compiling the program of `simulate_chunked(..., store=store)` in
    the background (`ExecutableStore.prepare`), from its inputs or only their shapes
    (`jax.ShapeDtypeStruct`s: `Scene.inputs_ahead`)."""
    chunk_cfg, state0, params = eqx.filter_eval_shape(
        lambda *a: _chunked_inputs(*a, config, n_chunks), path, state0, params)
    store.prepare(simulate, path, state0, params, chunk_cfg,
                  jax.ShapeDtypeStruct((), state0.t.dtype))


def simulate_chunked(path: FlowPath, state0: RunoutState, params: RunoutParams,
                     config: RunoutConfig, n_chunks: int, callback=None,
                     max_extra_chunks: int = 8, store=None) -> RunoutResult:
    """:func:`simulate` in `n_chunks` calls of one compiled program (n_saves / n_chunks saves
    each, the rate table built once), calling `callback(fraction_done, state)` between
    them, and returning early once the mass is frozen (`simulate`; the later saves would be
    frozen copies). Where the step budget runs short of `t_end_s`, up to
    `max_extra_chunks` more chunks follow (the budget follows the run); the result's
    `ran_out_of_steps` says if even that did not reach the end. For the CLI's progress bar;
    not for differentiation (use :func:`simulate`). `store`, an `ExecutableStore` to keep
    the compiled programs in between processes (the CLI's)."""
    chunk_cfg, state0, params = _chunked_inputs(path, state0, params, config, n_chunks)
    run = simulate if store is None else functools.partial(store.call, simulate)
    n = math.ceil(config.n_saves / chunk_cfg.n_saves)
    parts, s = [], state0
    for i in range(n + max_extra_chunks):
        t_stop = config.t_end_s * min(1.0, (i + 1) / n)
        r = run(path, s, params, chunk_cfg, np.asarray(t_stop, dtype=s.t.dtype))
        parts.append(r)
        s = r.final
        if callback is not None:
            callback(min(1.0, float(s.t) / config.t_end_s), s)
        if ((bool(s.held_all) and config.freezes_at_rest) or float(s.t) >= config.t_end_s
                or (bool(s.stopped) and config.freezes_when_stopped)):
            break
    # (NumPy: eager concatenates would each be compiled in every process)
    cat = lambda name: np.concatenate([np.asarray(getattr(p, name)) for p in parts])
    result = RunoutResult(t=cat("t"), x=cat("x"), u=cat("u"), volume=cat("volume"),
                        height=cat("height"), rate=cat("rate"), z_bed=cat("z_bed"), final=s,
                        initial=state0, path=path, t_end_s=np.asarray(config.t_end_s),
                        freezes_at_rest=config.freezes_at_rest,
                        freezes_when_stopped=config.freezes_when_stopped)
    if bool(_ran_out_of_steps(result)):
        warnings.warn(f"the step budget ran out at t = {float(s.t):.4g} s of {config.t_end_s:g} s, "
                      f"before the mass came to rest ({int(s.steps)} steps): the outputs are "
                      "those of an unfinished run; raise numerics.max_steps",
                      RuntimeWarning, stacklevel=2)
    return result
