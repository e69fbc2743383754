"""The distribution of the resting angle alpha0 and the pivot-angle helpers.

§3.4.3.2: alpha0 is normal(mean, sd) truncated to [0, pi/2 - theta] and renormalised
there (Fig. 3-8), or the "average" (uniform) distribution on the same support. The
support moves with the slope, so every function takes `slope_rad`.

§3.4.4 / §4.5.2: the mean follows from a pivoting angle phi_p; Li & Komar (1986) fitted
phi_p to grain size; Caquot [4-12] and Bishop [4-13] relate contact and bulk friction.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jax.scipy.special import ndtr, ndtri
from jaxtyping import Array, ArrayLike, Float

PdfKind = Literal["normal", "uniform"]
_TINY = 1e-300


class Alpha0Distribution(eqx.Module):
    """alpha0 ~ truncated normal(mean_rad, sd_rad) or uniform on [0, pi/2 - theta].

    `kind` is static. For `"uniform"` the mean and sd are carried but unused.
    """

    mean_rad: Float[Array, ""]
    sd_rad: Float[Array, ""]
    kind: PdfKind = eqx.field(static=True, default="normal")

    def _standardised(self, slope_rad):
        """Bounds in standard units, reflected so that the mean sits in the lower half.

        Reflection alpha -> (pi/2 - theta) - alpha keeps the CDF differences on the side
        of the normal where they are accurate. Returns (lo, hi, flip).
        """
        upper = jnp.pi / 2 - slope_rad
        flip = self.mean_rad > upper / 2
        mean = jnp.where(flip, upper - self.mean_rad, self.mean_rad)
        return -mean / self.sd_rad, (upper - mean) / self.sd_rad, flip

    def cdf(self, alpha_rad: ArrayLike, slope_rad: ArrayLike) -> Array:
        """P(alpha0 <= alpha) on the truncated support."""
        upper = jnp.pi / 2 - slope_rad
        a = jnp.clip(alpha_rad, 0.0, upper)
        if self.kind == "uniform":
            return a / upper
        lo, hi, flip = self._standardised(slope_rad)
        mass = jnp.maximum(ndtr(hi) - ndtr(lo), _TINY)
        x = jnp.where(flip, upper - a, a)
        mean = jnp.where(flip, upper - self.mean_rad, self.mean_rad)
        below = (ndtr((x - mean) / self.sd_rad) - ndtr(lo)) / mass
        return jnp.clip(jnp.where(flip, 1 - below, below), 0.0, 1.0)

    def icdf(self, q: ArrayLike, slope_rad: ArrayLike) -> Array:
        """The inverse CDF: the alpha0 below which a fraction q of the bed lies."""
        upper = jnp.pi / 2 - slope_rad
        if self.kind == "uniform":
            return q * upper
        lo, hi, flip = self._standardised(slope_rad)
        q_ref = jnp.where(flip, 1 - q, q)
        p_lo, p_hi = ndtr(lo), ndtr(hi)
        z = ndtri(jnp.clip(p_lo + q_ref * (p_hi - p_lo), _TINY, 1 - 1e-16))
        mean = jnp.where(flip, upper - self.mean_rad, self.mean_rad)
        x = jnp.clip(mean + self.sd_rad * z, 0.0, upper)
        return jnp.where(flip, upper - x, x)

    def pdf(self, alpha_rad: ArrayLike, slope_rad: ArrayLike) -> Array:
        """Probability density (1/rad) on the support, zero outside."""
        upper = jnp.pi / 2 - slope_rad
        inside = (alpha_rad >= 0) & (alpha_rad <= upper)
        if self.kind == "uniform":
            return jnp.where(inside, 1 / upper, 0.0)
        lo, hi, _ = self._standardised(slope_rad)
        mass = jnp.maximum(ndtr(hi) - ndtr(lo), _TINY)
        z = (alpha_rad - self.mean_rad) / self.sd_rad
        dens = jnp.exp(-0.5 * z**2) / (jnp.sqrt(2 * jnp.pi) * self.sd_rad * mass)
        return jnp.where(inside, dens, 0.0)


def li_komar_pivot_angle_deg(d_over_d50: ArrayLike, phi_deg: float = 32.0, exponent: float = 0.5):
    """Pivoting angle phi_p = 32 deg (D/D50)^-0.5 (Li & Komar 1986 power law, §3.4.4)."""
    return phi_deg * jnp.asarray(d_over_d50) ** (-exponent)


def alpha0_from_pivot_angle(pivot_rad: ArrayLike, slope_rad: ArrayLike = 0.0) -> Array:
    """alpha0 = pi/2 - phi_p - theta (§4.5.2, §6.5); with theta = 0 it is §3.4.4's pi/2 - phi_p."""
    return jnp.pi / 2 - jnp.asarray(pivot_rad) - jnp.asarray(slope_rad)


def caquot_bulk_friction(contact_friction_rad: ArrayLike) -> Array:
    """Caquot [4-12]: tan phi_cv = (pi/2) tan phi_mu; returns phi_cv (rad)."""
    return jnp.arctan(jnp.pi / 2 * jnp.tan(contact_friction_rad))


def caquot_contact_friction(bulk_friction_rad: ArrayLike) -> Array:
    """Inverse of :func:`caquot_bulk_friction`: phi_mu from phi_cv."""
    return jnp.arctan(2 / jnp.pi * jnp.tan(bulk_friction_rad))


def bishop_bulk_friction(contact_friction_rad: ArrayLike) -> Array:
    """Bishop [4-13]: sin phi_cv = 15 tan phi_mu / (10 + 3 tan phi_mu); returns phi_cv (rad)."""
    t = jnp.tan(contact_friction_rad)
    return jnp.arcsin(15 * t / (10 + 3 * t))


def bishop_contact_friction(bulk_friction_rad: ArrayLike) -> Array:
    """Inverse of :func:`bishop_bulk_friction`: tan phi_mu = 10 s / (15 - 3 s), s = sin phi_cv."""
    s = jnp.sin(bulk_friction_rad)
    return jnp.arctan(10 * s / (15 - 3 * s))
