"""Entrainment laws behind one interface, as the runout calls them per slice and step.

Each law is an `eqx.Module` whose parameters are array leaves and whose options are
static. `rate(flow, dt)` returns the bed-normal erosion rate (m/s, >= 0) for a batch of
slices; `needs` names the flow quantities of :class:`FlowAtBed` it reads, so a caller
(and a reader) can see what each law depends on.

- :class:`RollingLaw` - progressive scouring, thesis Ch. 3 / eq. [5-3]-[5-11].
- :class:`MedinaDynamic` - eq. [5-2] (Medina et al. 2008b): dz/dt = (tau_b - tau_res)/(rho V).
- :class:`MedinaStatic` - eq. [5-1] (Medina et al. 2008a): erode the depth h_ent that
  restores equilibrium, each step.
- :class:`GrowthLaw` - eq. [2-20] (McDougall & Hungr 2005): dz/dt = E h v.
- :class:`ConstantRate` - a prescribed rate.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._grain import GRAVITY
from ._rate import Bed, RateTable, rolling_rate_from_stress
from ._rolling import Method


class FlowAtBed(eqx.Module):
    """What the flow presents to the bed under each slice (arrays of one shape)."""

    shear_stress_pa: Float[Array, ...]  # basal shear stress of the flow, tau_b
    slope_rad: Float[Array, ...]  # the current bed's slope
    height_m: Float[Array, ...]  # flow depth normal to the bed
    speed_mps: Float[Array, ...]  # |depth-averaged velocity|
    density_kgm3: Float[Array, ...]  # bulk density of the flow


class EntrainmentLaw(eqx.Module):
    """Base: `rate(flow, dt) -> Float[Array, '...']` in m/s (bed-normal).

    `tapers_at_rest`: the runout tapers this law's rate to zero as a slice comes to rest
    (a stress-driven rate would otherwise jump to zero on the step the slice is held)."""

    needs: ClassVar[tuple[str, ...]] = ()
    tapers_at_rest: ClassVar[bool] = True

    def rate(self, flow: FlowAtBed, dt) -> Array:  # pragma: no cover - interface
        raise NotImplementedError

    @property
    def needs_preparing(self) -> bool:
        """Whether `prepare` makes a different law (else a run skips it)."""
        return False

    def prepare(self, slope_max_rad) -> EntrainmentLaw:
        """The law as one run evaluates it (called once per run, inside the trace, with
        the steepest slope it will see); by default the law itself."""
        return self


class RollingLaw(EntrainmentLaw):
    """Progressive scouring: E(tau_b, theta) from :func:`jaxflow.rolling_rate`.

    `table = (per_decade, n_slope)` (the default) makes a run tabulate the rate once over
    (tau, theta) (:class:`jaxflow.RateTable`) and interpolate it per slice and step;
    `table = None` calls the kernel for every slice at every entrainment step (the
    reference; 10-20 x slower on Tsing Shan, docs/benchmarks.md).
    """

    bed: Bed
    method: Method = eqx.field(static=True, default="quadrature")
    n_alpha: int = eqx.field(static=True, default=24)
    n_time: int = eqx.field(static=True, default=8)  # E to ~1e-8 (docs/benchmarks.md)
    table: tuple[int, int] | None = eqx.field(static=True, default=(16, 24))
    needs: ClassVar[tuple[str, ...]] = ("shear_stress_pa", "slope_rad")

    def _options(self):
        return dict(method=self.method, n_alpha=self.n_alpha, n_time=self.n_time)

    def rate(self, flow: FlowAtBed, dt=None) -> Array:
        f = lambda tau, th: rolling_rate_from_stress(self.bed, tau, th, **self._options())
        tau = jnp.maximum(flow.shear_stress_pa, 0.0)
        theta = jnp.clip(flow.slope_rad, 0.0, jnp.pi / 2 - 1e-6)
        return jax.vmap(f)(tau.ravel(), theta.ravel()).reshape(tau.shape)

    @property
    def needs_preparing(self) -> bool:
        return self.table is not None

    def prepare(self, slope_max_rad) -> EntrainmentLaw:
        if self.table is None:
            return self
        per_decade, n_slope = self.table
        return TabulatedRollingLaw(RateTable.build(
            self.bed, slope_max_rad, per_decade=per_decade, n_slope=n_slope, **self._options()))


class TabulatedRollingLaw(EntrainmentLaw):
    """:class:`RollingLaw` through its per-run :class:`jaxflow.RateTable` (made by
    `RollingLaw.prepare`; not built by hand)."""

    table: RateTable
    needs: ClassVar[tuple[str, ...]] = ("shear_stress_pa", "slope_rad")

    def rate(self, flow: FlowAtBed, dt=None) -> Array:
        return self.table(flow.shear_stress_pa, flow.slope_rad)


def _medina_resistance(flow: FlowAtBed, cohesion_pa, bed_friction_rad):
    """tau_res = c + rho g h cos(theta) tan(phi_bed): the bed's Coulomb strength."""
    return cohesion_pa + flow.density_kgm3 * GRAVITY * flow.height_m * jnp.cos(
        flow.slope_rad
    ) * jnp.tan(bed_friction_rad)


class MedinaDynamic(EntrainmentLaw):
    """dz/dt = (tau_b - tau_res) / (rho V), eq. [5-2], zero where tau_b <= tau_res.

    The law is singular as V -> 0; V is floored at `min_speed_mps` (default 0.1 m/s,
    a documented choice), which bounds the rate of a slow, over-stressed flow.
    """

    bed_friction_rad: Float[Array, ""]
    cohesion_pa: Float[Array, ""] = eqx.field(default_factory=lambda: jnp.asarray(0.0))
    min_speed_mps: float = eqx.field(static=True, default=0.1)
    needs: ClassVar[tuple[str, ...]] = (
        "shear_stress_pa", "slope_rad", "height_m", "speed_mps", "density_kgm3")

    def rate(self, flow: FlowAtBed, dt=None) -> Array:
        excess = flow.shear_stress_pa - _medina_resistance(
            flow, self.cohesion_pa, self.bed_friction_rad)
        speed = jnp.maximum(flow.speed_mps, self.min_speed_mps)
        return jnp.maximum(excess, 0.0) / (flow.density_kgm3 * speed)


class MedinaStatic(EntrainmentLaw):
    """Erode the depth h_ent that restores the equilibrium of eq. [5-1] each step:

        tau_b + h_ent rho g sin(theta) = c + (h + h_ent) rho g cos(theta) tan(phi_bed)
        => h_ent = (tau_b - tau_res) / (rho g (cos(theta) tan(phi_bed) - sin(theta))).

    Returned as the rate h_ent / dt: by construction the static law's depth per step does
    not depend on dt, so its rate does. Where the bed is steeper than its own friction
    angle the denominator is floored at rho g * 0.01 (the erodible layer then limits the
    depth in the runout).
    """

    bed_friction_rad: Float[Array, ""]
    cohesion_pa: Float[Array, ""] = eqx.field(default_factory=lambda: jnp.asarray(0.0))
    needs: ClassVar[tuple[str, ...]] = (
        "shear_stress_pa", "slope_rad", "height_m", "density_kgm3")

    def rate(self, flow: FlowAtBed, dt) -> Array:
        excess = flow.shear_stress_pa - _medina_resistance(
            flow, self.cohesion_pa, self.bed_friction_rad)
        stab = jnp.cos(flow.slope_rad) * jnp.tan(self.bed_friction_rad) - jnp.sin(flow.slope_rad)
        depth = jnp.maximum(excess, 0.0) / (flow.density_kgm3 * GRAVITY * jnp.maximum(stab, 0.01))
        return depth / dt


class GrowthLaw(EntrainmentLaw):
    """dz/dt = E h v, eq. [2-20], with E the volume growth rate (1/m)."""

    growth_rate_per_m: Float[Array, ""]
    needs: ClassVar[tuple[str, ...]] = ("height_m", "speed_mps")
    tapers_at_rest: ClassVar[bool] = False  # already proportional to the speed

    def rate(self, flow: FlowAtBed, dt=None) -> Array:
        return self.growth_rate_per_m * flow.height_m * flow.speed_mps


class ConstantRate(EntrainmentLaw):
    """A prescribed erosion rate (m/s) under every moving slice: for tests (docs/verification.md B6)
    and for back-analyses where only a mean rate is known."""

    rate_mps: Float[Array, ""]
    needs: ClassVar[tuple[str, ...]] = ()
    tapers_at_rest: ClassVar[bool] = False  # prescribed

    def rate(self, flow: FlowAtBed, dt=None) -> Array:
        return jnp.broadcast_to(self.rate_mps, flow.height_m.shape)


def growth_rate_from_volumes(volume_in_m3, volume_out_m3, path_length_m):
    """E = ln(V_f / V_0) / s, eq. [2-21] (uniform erosion along the zone)."""
    return jnp.log(jnp.asarray(volume_out_m3) / volume_in_m3) / path_length_m
