"""The bed grain of the progressive-scouring model and its force thresholds.

Thesis Ch. 3 §3.4.1 and Appendix A. A grain is a 2D rod of radius ``R = d50/2`` and
length ``L = 1 m``; its mass is ``m = pi R^2 rho_b`` (per metre of rod, Appendix A).
The drag ``T`` acts at the centre, parallel to the slope; the grain pivots about its
contact point ``O`` with the downstream neighbour (Fig. 3-1). ``alpha`` is the angle
between the slope and the line of centres; the grain is entrained when that line is
vertical, ``alpha = pi/2 - theta``.

All angles in this module are radians; forces N (per metre of rod), stresses Pa.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

GRAVITY = 9.81  # m/s^2, as in every benchmark of docs/verification.md
ROD_LENGTH_M = 1.0  # L of Appendix A ("L = 1 m for 2D")

Inertia = Literal["thesis", "disk"]


class Grain(eqx.Module):
    """A bed grain: radius, density, moment of inertia convention and contact friction.

    **Arguments:**

    - `radius_m`: R = d50 / 2.
    - `density_kgm3`: rho_b, the solid density of the bed grain.
    - `inertia`: `"thesis"` (default) uses I = m (3 R^2 + L^2) / 12 with L = 1 m, the
      rod turning about a diameter, as Appendix A writes it; `"disk"` uses I = m R^2 / 2,
      the rod turning about its own axis. For d50 = 4 mm the thesis's I is ~2e4 times
      m R^2, so rolling is ~100x slower than with the disk (rate ~ 1/t ~ 1/sqrt(I + m R^2)
      far from threshold). The default is the thesis's because every calibrated number in
      the thesis (0.0038 m/s for the flume, the case parameters of Ch. 5-7) was obtained
      with it; the disk is the textbook value for a rolling cylinder.
    - `contact_friction`: the grain-grain contact friction coefficient mu, or `None`
      for pure rolling (no slip, the Ch. 3 assumption). Its presence is structural:
      `None` compiles the pure-rolling kernel only.
    """

    radius_m: Float[Array, ""]
    density_kgm3: Float[Array, ""]
    contact_friction: Float[Array, ""] | None
    inertia: Inertia = eqx.field(static=True, default="thesis")

    @property
    def mass(self) -> Float[Array, ""]:
        """m = pi R^2 rho_b (Appendix A, per metre of rod)."""
        return jnp.pi * self.radius_m**2 * self.density_kgm3 * ROD_LENGTH_M

    @property
    def moment_of_inertia(self) -> Float[Array, ""]:
        """I about the centre: thesis m (3R^2 + L^2)/12 [A-1], or disk m R^2 / 2."""
        m, r = self.mass, self.radius_m
        if self.inertia == "thesis":
            return m * (3 * r**2 + ROD_LENGTH_M**2) / 12
        return m * r**2 / 2

    @property
    def pivot_inertia(self) -> Float[Array, ""]:
        """J = I + m R^2, the inertia about the contact point O [A-8]."""
        return self.moment_of_inertia + self.mass * self.radius_m**2

    @property
    def kappa(self) -> Float[Array, ""]:
        """I / (I + m R^2): the share of the net driving force the contact friction carries."""
        return self.moment_of_inertia / self.pivot_inertia


def drag_from_stress(shear_stress_pa: ArrayLike, radius_m: ArrayLike) -> Array:
    """T = tau * 2R * 1 m: stress on the grain's area projected on the slope (§3.6)."""
    return jnp.asarray(shear_stress_pa) * 2 * jnp.asarray(radius_m) * ROD_LENGTH_M


def stress_from_drag(drag_n: ArrayLike, radius_m: ArrayLike) -> Array:
    """tau = T / (2R * 1 m), the inverse of :func:`drag_from_stress`."""
    return jnp.asarray(drag_n) / (2 * jnp.asarray(radius_m) * ROD_LENGTH_M)


def rolling_threshold(grain: Grain, slope_rad: ArrayLike, alpha0_rad: ArrayLike) -> Array:
    """T_R(alpha0) = pi R^2 rho_b g cos(theta + alpha0) / sin(alpha0), eq. [3-1].

    Infinite at alpha0 = 0 (a grain lying flat against its neighbour never pivots);
    zero at alpha0 = pi/2 - theta.
    """
    theta, a0 = jnp.asarray(slope_rad), jnp.asarray(alpha0_rad)
    s = jnp.sin(a0)
    safe = jnp.where(s > 0, s, 1.0)
    return jnp.where(s > 0, grain.mass * GRAVITY * jnp.cos(theta + a0) / safe, jnp.inf)


def alpha0_min(grain: Grain, drag_n: ArrayLike, slope_rad: ArrayLike) -> Array:
    """The smallest resting angle the drag can pivot: the root of T = T_R(alpha0).

    From [3-1], T sin a = m g (cos theta cos a - sin theta sin a), so
    tan alpha0_min = m g cos theta / (T + m g sin theta). Grains with alpha0 above it move.
    T <= 0 gives pi/2 - theta (nothing moves).
    """
    theta = jnp.asarray(slope_rad)
    mg = grain.mass * GRAVITY
    t = jnp.maximum(jnp.asarray(drag_n), 0.0)
    return jnp.arctan2(mg * jnp.cos(theta), t + mg * jnp.sin(theta))


def shear_threshold(
    grain: Grain,
    slope_rad: ArrayLike,
    flow_height_m: ArrayLike,
    flow_density_kgm3: ArrayLike,
    bed_friction_rad: ArrayLike,
) -> Array:
    """T_s = (rho_f g h + rho_b g 2R) cos(theta) tan(phi) 2R - rho_b g 4R^2 sin(theta), [3-2].

    The drag for shear failure of the top layer (one grain diameter thick) under a flow of
    height h and density rho_f, with phi the bed's internal friction angle.
    """
    r, rho_b = grain.radius_m, grain.density_kgm3
    theta = jnp.asarray(slope_rad)
    sigma = flow_density_kgm3 * GRAVITY * flow_height_m + rho_b * GRAVITY * 2 * r
    return sigma * jnp.cos(theta) * jnp.tan(bed_friction_rad) * 2 * r - (
        rho_b * GRAVITY * 4 * r**2 * jnp.sin(theta)
    )


MODES = ("none", "rolling", "rolling_and_shear", "shear")


def erosion_mode(drag_n: ArrayLike, rolling_threshold_n: ArrayLike, shear_threshold_n) -> Array:
    """The erosion mode of §3.4.2.1 as an index into :data:`MODES`.

    T < min(T_R, T_s): 0 "none"; T_R < T < T_s: 1 "rolling"; T above both: 2
    "rolling_and_shear"; T_s < T < T_R: 3 "shear" (Fig. 3-4 leaves this corner unnamed).
    `shear_threshold_n` may be `None` (flow height unknown): then only 0 or 1.
    The rate jaxflow computes is the rolling rate in every mode: the thesis gives no rate
    for the shear part (docs/model.md §1), and jaxflow adds none (a documented choice).
    """
    t = jnp.asarray(drag_n)
    rolls = t > rolling_threshold_n
    if shear_threshold_n is None:
        return jnp.where(rolls, 1, 0)
    shears = t > shear_threshold_n
    return jnp.where(rolls, jnp.where(shears, 2, 1), jnp.where(shears, 3, 0))


def minimum_contact_friction(
    grain: Grain, drag_n: ArrayLike, slope_rad: ArrayLike, alpha_rad: ArrayLike
) -> Array:
    """mu_min = F / N along the path, eq. [A-17], with [A-15] and [A-16].

    With the pivot law [A-8], F = m R alpha'' + m g cos(alpha+theta) - T sin(alpha)
    = -kappa D, where D = T sin(alpha) - m g cos(alpha + theta) is the net driving force
    and kappa = I / (I + m R^2); N = m g sin(alpha + theta) + T cos(alpha) [A-16]. So
    mu_min = kappa D / N (a negative value means the grain is not driven: no slip).
    """
    t, theta, a = jnp.asarray(drag_n), jnp.asarray(slope_rad), jnp.asarray(alpha_rad)
    mg = grain.mass * GRAVITY
    d = t * jnp.sin(a) - mg * jnp.cos(a + theta)
    n = mg * jnp.sin(a + theta) + t * jnp.cos(a)
    return grain.kappa * d / n


def slip_onset_angle(grain: Grain, drag_n: ArrayLike, slope_rad: ArrayLike) -> Array:
    """alpha_s, where the contact friction mu first equals mu_min [A-17] (docs/slip.md).

    kappa (T sin a - m g cos(a+theta)) = mu (m g sin(a+theta) + T cos a) gives
    tan alpha_s = (kappa m g cos theta + mu (T + m g sin theta))
                  / (kappa (T + m g sin theta) - mu m g cos theta).
    mu_min grows monotonically along the path, so the grain rolls on
    [alpha0, alpha_s) and slips on [alpha_s, pi/2 - theta] - at most one switch, never
    back to rolling. Pure rolling (`contact_friction is None`) gives +inf.
    """
    if grain.contact_friction is None:
        return jnp.full(jnp.shape(drag_n), jnp.inf)
    mu, k = grain.contact_friction, grain.kappa
    theta = jnp.asarray(slope_rad)
    mg = grain.mass * GRAVITY
    tp = jnp.maximum(jnp.asarray(drag_n), 0.0) + mg * jnp.sin(theta)
    return jnp.arctan2(k * mg * jnp.cos(theta) + mu * tp, k * tp - mu * mg * jnp.cos(theta))
