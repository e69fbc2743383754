"""The progressive-scouring entrainment rate (thesis §3.4.3, eqs. [3-7], [3-8], [5-11]).

    E(T, theta) = int over alpha0 of E_i(alpha0) p(alpha0) d alpha0,
    E_i = 2 R sin(alpha0) / t(alpha0)            (slope-normal depth per grain / time)

with p the truncated alpha0 PDF. Grains with T <= T_R(alpha0), i.e. alpha0 <= alpha0_min,
do not move and give zero. The thesis sums over 1-degree bins (eq. [3-8], garbled);
jaxflow integrates in probability space, alpha0 = F^-1(q), on [F(alpha0_min), 1], with the
map q = q_min + (1 - q_min)(3 w^2 - 2 w^3) that clusters Gauss-Legendre nodes at both ends:
at alpha0_min E_i vanishes like 1/log (t diverges), and at pi/2 - theta it grows like
1/sqrt(pi/2 - theta - alpha0); the map makes both ends smooth in w. Working in
probability space keeps a narrow PDF (sd -> 0) exact and a wide one (sd -> inf) uniform.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Float

from . import _validate as check
from ._compiled import compiled
from ._distribution import Alpha0Distribution
from ._grain import GRAVITY, Grain, Inertia, alpha0_min, drag_from_stress, slip_onset_angle
from ._rolling import Method, gauss_legendre, rolling_time


# The rolling grain's radius R as a multiple of d50: the thesis takes R = d50 / 2 in Ch. 3
# (§3.3.1, "R is assumed to be equal to d50/2") and App. A ("d50/2 can be used"), and
# R = d50 in Ch. 6 and 7 ("d50 is adopted here"). docs/model.md §1.
GRAIN_RADIUS = {"half_d50": 0.5, "d50": 1.0}


class Bed(eqx.Module):
    """The erodible bed as the rolling law sees it: a grain and its alpha0 distribution."""

    grain: Grain
    alpha0: Alpha0Distribution

    @classmethod
    def from_units(
        cls,
        *,
        d50_mm: float,
        particle_density_kgm3: float,
        alpha0_mean_deg: float,
        alpha0_sd_rad: float,
        pdf: str = "normal",  # a PdfKind; any other value is refused by name below
        contact_friction: float | None = None,
        inertia: Inertia = "thesis",
        grain_radius: str = "half_d50",
    ) -> Bed:
        """Build a bed from user units, refusing bad values with a ValueError that names
        the argument. `contact_friction=None` is pure rolling (no slip); `grain_radius`:
        R = d50 / 2 ("half_d50") or d50 (:data:`GRAIN_RADIUS`)."""
        check.positive("d50_mm", d50_mm)
        check.positive("particle_density_kgm3", particle_density_kgm3)
        check.in_range("alpha0_mean_deg", alpha0_mean_deg, 0.0, 90.0, hi_open=True, unit="deg")
        check.positive("alpha0_sd_rad", alpha0_sd_rad)
        check.choice("pdf", pdf, ("normal", "uniform"))
        check.choice("inertia", inertia, ("thesis", "disk"))
        check.choice("grain_radius", grain_radius, tuple(GRAIN_RADIUS))
        if contact_friction is not None:
            check.positive("contact_friction", contact_friction)
        f = lambda v: jnp.asarray(v, dtype=float)
        grain = Grain(
            radius_m=f(d50_mm) / 1000 * GRAIN_RADIUS[grain_radius],
            density_kgm3=f(particle_density_kgm3),
            contact_friction=None if contact_friction is None else f(contact_friction),
            inertia=inertia,
        )
        dist = Alpha0Distribution(jnp.deg2rad(f(alpha0_mean_deg)), f(alpha0_sd_rad), pdf)
        return cls(grain, dist)

    def check_slope(self, slope_rad, name: str = "slope_rad") -> None:
        """Refuse a slope outside [0, 90 deg) or one whose support excludes the mean."""
        check.slope_rad(name, slope_rad)
        mean = check.concrete(self.alpha0.mean_rad)
        theta = check.concrete(slope_rad)
        if self.alpha0.kind == "normal" and mean is not None and theta is not None:
            if (mean > jnp.pi / 2 - theta).any():
                raise ValueError(
                    f"alpha0_mean_deg = {float(jnp.rad2deg(mean)):.6g} lies outside the alpha0 "
                    f"support [0, 90 - slope] = [0, {float(90 - jnp.rad2deg(theta).max()):.6g}] deg"
                )


@compiled
def rolling_rate(
    bed: Bed,
    drag_n: ArrayLike,
    slope_rad: ArrayLike,
    *,
    method: Method = "quadrature",
    n_alpha: int = 24,
    n_time: int = 16,
    **ode_options,
) -> Float[Array, ""]:
    """Entrainment rate E (m/s, slope-normal) for a drag T (N per metre of rod) at slope theta.

    Scalar in, scalar out; vmap for batches (:func:`rolling_rate_batch`). Smooth and
    differentiable in T, theta and the distribution's mean and sd; zero for T <= 0.

    **Arguments:**

    - `method`: how t(alpha0) is computed, `"quadrature"` (first integral) or `"ode"`
      (diffrax, vmapped over the alpha0 nodes; `ode_options` go to :func:`rolling_time`).
    - `n_alpha`: Gauss-Legendre nodes over alpha0 (probability space).
    - `n_time`: Gauss-Legendre nodes per phase of t(alpha0) (quadrature path).
    """
    drag_n = jnp.asarray(drag_n, dtype=float)
    theta = jnp.asarray(slope_rad, dtype=float)
    grain, dist = bed.grain, bed.alpha0
    q_min = dist.cdf(alpha0_min(grain, drag_n, theta), theta)
    active = (drag_n > 0) & (q_min < 1)
    q_min = jnp.where(active, q_min, 0.5)
    drag = jnp.where(active, drag_n, 1.0)

    # Split at the slip-onset angle: t(alpha0) has a sqrt kink there (docs/slip.md).
    edges = [q_min, jnp.ones_like(q_min)]
    if grain.contact_friction is not None:
        a_s = jnp.clip(slip_onset_angle(grain, drag, theta), 0.0, jnp.pi / 2 - theta)
        edges.insert(1, jnp.clip(dist.cdf(a_s, theta), q_min, 1.0))

    w_nodes, w_weights = gauss_legendre(n_alpha)
    phi = 3 * w_nodes**2 - 2 * w_nodes**3
    dphi = 6 * w_nodes * (1 - w_nodes)
    rate = 0.0
    for q_lo, q_hi in zip(edges[:-1], edges[1:]):
        q = q_lo + (q_hi - q_lo) * phi
        a0 = dist.icdf(q, theta)
        times = jax.vmap(
            lambda a: rolling_time(grain, drag, theta, a, method=method, n_nodes=n_time,
                                   **ode_options)
        )(a0)
        ok = jnp.isfinite(times) & (times > 0)
        e_i = jnp.where(ok, 2 * grain.radius_m * jnp.sin(a0) / jnp.where(ok, times, 1.0), 0.0)
        rate = rate + (q_hi - q_lo) * jnp.sum(w_weights * dphi * e_i)
    return jnp.where(active, rate, 0.0)


def rolling_rate_from_stress(bed: Bed, shear_stress_pa, slope_rad, **kwargs):
    """:func:`rolling_rate` with the drag from a basal shear stress, T = tau 2R (1 m)."""
    return rolling_rate(bed, drag_from_stress(shear_stress_pa, bed.grain.radius_m), slope_rad,
                        **kwargs)


@eqx.filter_jit
def rolling_rate_batch(bed: Bed, shear_stress_pa, slope_rad, *, method: Method = "quadrature",
                       n_alpha: int = 24, n_time: int = 16):
    """One compiled call for a batch of (tau, theta) pairs (the runout's per-slice call)."""
    return jax.vmap(
        lambda s, t: rolling_rate_from_stress(bed, s, t, method=method, n_alpha=n_alpha,
                                              n_time=n_time)
    )(jnp.asarray(shear_stress_pa, float), jnp.asarray(slope_rad, float))


def _catmull_rom(f, n: int):
    """Indices (..., 4) into the ghost-padded values (:func:`_pad_linear`), Catmull-Rom
    weights (..., 4) and their derivatives in f (..., 4), at f, a position in grid steps
    on a uniform grid of n nodes.

    C1 piecewise cubic through the nodes (Catmull & Rom 1974), with linearly extrapolated
    ghost nodes at both ends (so the end cells are not biased); outside the grid the end
    value is held (the fraction is clipped to [0, 1] in the end cells, and the slopes are
    zero there)."""
    i = jnp.clip(jnp.floor(f), 0, n - 2).astype(jnp.int32)
    t = jnp.clip(f - i, 0.0, 1.0)
    t2, t3 = t * t, t * t * t
    w = jnp.stack([(-t3 + 2 * t2 - t) / 2, (3 * t3 - 5 * t2 + 2) / 2,
                   (-3 * t3 + 4 * t2 + t) / 2, (t3 - t2) / 2], axis=-1)
    held = ((f < 0) | (f > n - 1))[..., None]
    dw = jnp.stack([(-3 * t2 + 4 * t - 1) / 2, (9 * t2 - 10 * t) / 2,
                    (-9 * t2 + 8 * t + 1) / 2, (3 * t2 - 2 * t) / 2], axis=-1)
    return i[..., None] + jnp.arange(4).reshape((1,) * i.ndim + (4,)), w, jnp.where(held, 0.0, dw)


def _gathered(values, f, g):
    """The weights, slopes and the 4 x 4 nodes around (f, g) (`_catmull_rom` per axis)."""
    i, wi, dwi = _catmull_rom(f, values.shape[0] - 2)
    j, wj, dwj = _catmull_rom(g, values.shape[1] - 2)
    return wi, wj, dwi, dwj, (i[..., :, None], j[..., None, :])


@jax.custom_jvp
def _interpolate(values, f, g):
    """Tensor-product Catmull-Rom interpolation of the ghost-padded `values` at (f, g), in
    grid steps along each axis."""
    wi, wj, _, _, at = _gathered(values, f, g)
    return jnp.einsum("...a,...b,...ab->...", wi, wj, values[at])


def _interpolate_jvp(primals, tangents):
    """Its forward-mode derivative from the slopes in f and g, contracted once with the
    nodes and then scaled by each tangent; differentiated as written, each tangent's weights
    would be contracted on their own (docs/benchmarks.md, "What a step costs")."""
    values, f, g = primals
    dv, df, dg = tangents
    wi, wj, dwi, dwj, at = _gathered(values, f, g)
    nodes = values[at]
    out = jnp.einsum("...a,...b,...ab->...", wi, wj, nodes)
    slopes = jnp.einsum("...ka,...kb,...ab->...k", jnp.stack([dwi, wi], axis=-2),
                        jnp.stack([wj, dwj], axis=-2), nodes)
    tangent = jnp.zeros_like(out)
    if not isinstance(df, SymbolicZero):
        tangent = tangent + slopes[..., 0] * df
    if not isinstance(dg, SymbolicZero):
        tangent = tangent + slopes[..., 1] * dg
    if not isinstance(dv, SymbolicZero):
        tangent = tangent + jnp.einsum("...a,...b,...ab->...", wi, wj, dv[at])
    return out, tangent


_interpolate.defjvp(_interpolate_jvp, symbolic_zeros=True)


def _pad_linear(a, axis):
    """`a` with one ghost node at each end of `axis`, linearly extrapolated."""
    take = lambda i: jax.lax.slice_in_dim(a, i, i + 1, axis=axis)
    n = a.shape[axis]
    first, second, before, last = take(0), take(1), take(n - 2), take(n - 1)
    return jnp.concatenate([2 * first - second, a, 2 * last - before], axis=axis)


def _table_nodes(per_decade: int, n_slope: int, decades: int):
    """The table's nodes as NumPy constants (T / m g, theta / slope_max), each
    (n_drag, n_slope) (RateTable's grid)."""
    n_drag = decades * per_decade + 1
    s = np.log(RateTable.LOW) + np.linspace(0.0, decades * np.log(10.0), n_drag)
    return tuple(np.meshgrid(np.exp(s), np.linspace(0.0, 1.0, n_slope), indexing="ij"))


# Nodes per chunk of a table column's tangent (`_log_rate_table`): on the 2-core development
# machine 256 took the column of Tsing Shan's table in half the time of one pass over all
# 2328 nodes, whose intermediates at every alpha0 and time node do not stay in cache.
_TANGENT_CHUNK = 256


def _log_rate_table(nodes, rate_options):
    """ln(E + FLOOR) at the table's nodes as a function of (bed, slope_max).

    Its forward-mode rule takes the table's derivative in each scalar leaf that carries a
    tangent (the alpha0 mean, say) as a column computed from the primal inputs alone, and
    scales it by the tangent. A Jacobian (several tangents at once, `jax.jacfwd`) then
    differentiates the table once per leaf, not once per tangent, and reverse mode stores
    the columns rather than the kernel's intermediates. The table and its columns come from
    one jvp of the kernel, in chunks of `_TANGENT_CHUNK` nodes; the derivatives are
    autodiff's."""
    drag_factor, frac = (np.ravel(a) for a in nodes)
    shape, n = nodes[0].shape, drag_factor.size

    def at(bed, slope_max, drag_factor, frac):
        drag = bed.grain.mass * GRAVITY * drag_factor
        return jnp.log(rolling_rate(bed, drag, frac * slope_max, **rate_options)
                       + RateTable.FLOOR)

    @jax.custom_jvp
    def table(bed, slope_max):
        return jax.vmap(at, in_axes=(None, None, 0, 0))(bed, slope_max, drag_factor,
                                                        frac).reshape(shape)

    # the nodes in chunks, the last padded with its last node (a remainder of another size
    # would be a second copy of the kernel's tangent to compile)
    n_chunks = -(-n // _TANGENT_CHUNK)
    padded = lambda a: np.pad(a, (0, n_chunks * _TANGENT_CHUNK - n), mode="edge").reshape(
        n_chunks, -1)
    chunks = (padded(drag_factor), padded(frac))

    def with_columns(primals, units):  # (table, its derivative along each of `units`)
        def node(drag_factor, frac):
            f = lambda b, m: at(b, m, drag_factor, frac)
            return jax.vmap(lambda u: jax.jvp(f, primals, u), out_axes=(None, 0))(units)

        value, columns = jax.lax.map(lambda chunk: jax.vmap(node)(*chunk), chunks)
        ravel = lambda a, lead: a.reshape(*lead, -1)[..., :n].reshape(*lead, *shape)
        k = columns.shape[-1]
        return ravel(value, ()), ravel(jnp.moveaxis(columns, -1, 0), (k,))

    def table_jvp(primals, tangents):
        is_zero = lambda t: isinstance(t, SymbolicZero)
        leaves, treedef = jax.tree.flatten(primals)
        d_leaves = jax.tree.leaves(tangents, is_leaf=is_zero)
        zeros = [jnp.zeros_like(leaf) for leaf in leaves]
        units, scales = [], []
        for i, (leaf, d) in enumerate(zip(leaves, d_leaves, strict=True)):
            if is_zero(d):
                continue
            scalar = jnp.ndim(leaf) == 0  # (a Bed's leaves are; an array leaf: its own tangent)
            units.append(treedef.unflatten(
                [*zeros[:i], jnp.ones_like(leaf) if scalar else d, *zeros[i + 1:]]))
            scales.append(d if scalar else 1.0)
        if not units:
            return table(*primals), jnp.zeros(shape)
        value, columns = with_columns(primals, jax.tree.map(lambda *u: jnp.stack(u), *units))
        return value, sum(c * d for c, d in zip(columns, scales))

    table.defjvp(table_jvp, symbolic_zeros=True)
    return table


class RateTable(eqx.Module):
    """E(tau, theta) of :func:`rolling_rate` tabulated once per run, then interpolated.

    Within one runout the bed (grain, alpha0 PDF) is fixed, so the rate is a function of the
    basal shear stress and the slope alone; tabulating it costs `n_drag * n_slope` kernel
    calls per run instead of one per slice per entrainment step (4000 x 30 for Tsing Shan).
    The table is built inside the traced run from the bed's (differentiable) parameters, so
    gradients w.r.t. the alpha0 mean and sd flow through its nodes.

    Grid: s = ln(T / m g) uniform over `decades` decades from 1e-2 (T the drag [3-1], m g
    the grain's weight per metre, the natural drag scale: the threshold T_R / m g is
    cos(theta)/tan(alpha0) - sin(theta) ~ 0.1-10), `per_decade` nodes per decade; theta
    uniform on [0, slope_max]. Interpolated: ln(E + E_floor) by tensor-product Catmull-Rom
    (C1, so d E / d tau is continuous); E_floor = 1e-12 m/s keeps the logarithm finite
    where no grain moves. Below the grid E falls linearly in T to 0; above it and beyond
    slope_max the end values are held. The interpolation error is measured by
    `jaxflow bench` (benchmarks/bench.py, docs/benchmarks.md) and asserted in tests/test_kernel.py.
    """

    log_rate: Float[Array, "n_drag_ghost n_slope_ghost"]  # with two ghost nodes per axis
    weight_n: Float[Array, ""]  # m g per metre of rod
    radius_m: Float[Array, ""]
    slope_max_rad: Float[Array, ""]
    per_decade: int = eqx.field(static=True)
    decades: int = eqx.field(static=True)

    LOW: ClassVar[float] = 1e-2  # T / m g at the first node
    FLOOR: ClassVar[float] = 1e-12  # m/s

    @classmethod
    def build(cls, bed: Bed, slope_max_rad, *, per_decade: int = 16, n_slope: int = 24,
              decades: int = 6, **rate_options) -> RateTable:
        slope_max = jnp.asarray(slope_max_rad, dtype=float)
        nodes = _table_nodes(per_decade, n_slope, decades)
        log_rate = _log_rate_table(nodes, rate_options)(bed, slope_max)
        log_rate = _pad_linear(_pad_linear(log_rate, 0), 1)
        return cls(log_rate, bed.grain.mass * GRAVITY, bed.grain.radius_m, slope_max,
                   per_decade, decades)

    def __call__(self, shear_stress_pa, slope_rad):
        n_slope = self.log_rate.shape[1] - 2
        drag = drag_from_stress(jnp.maximum(shear_stress_pa, 0.0), self.radius_m)
        low = self.LOW * self.weight_n
        s = jnp.log(jnp.maximum(drag, low) / self.weight_n)
        f = (s - jnp.log(self.LOW)) / (jnp.log(10.0) / self.per_decade)
        g = jnp.asarray(slope_rad) / (self.slope_max_rad / (n_slope - 1))
        log_e = _interpolate(self.log_rate, f, g)
        rate = jnp.maximum(jnp.exp(log_e) - self.FLOOR, 0.0)
        return jnp.where(drag < low, rate * drag / low, rate)
