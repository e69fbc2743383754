"""The 2D longitudinal path: a profile (x, z), its erodible bed and the channel width.

The bed is stored as finite-volume cells along the horizontal coordinate x (edges
`x_edges`, elevations `z` at the cell centres, a rigid floor `z_rigid` below the erodible
layer). Volumes are exact on cells: a cell lowered by dz over its width dx gives up
dz * dx * W. Geometry seen by the slices interpolates the cell centres linearly, so it
changes as the bed is eroded (thesis §5.4.2: "the slope used for entrainment follows the
bed"). Beyond the last profile point the bed is flat at the end elevation (documented:
a flow that reaches the end of the profile runs onto a horizontal plane, and the result's
`reached_end` flag says so).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _validate as check


class FlowPath(eqx.Module):
    """Uniform bed cells along x (`from_profile` makes them: the lookups below rely on equal
    cell sizes). `width_m` is a scalar (constant width) or one value per cell."""

    x_edges: Float[Array, " n_edges"]  # n_cells + 1
    z0: Float[Array, " n_cells"]  # initial bed elevation at cell centres
    z_rigid: Float[Array, " n_cells"]  # rigid floor (= z0 outside erodible zones)
    width_m: Float[Array, ...]

    @property
    def x_centres(self):
        return (self.x_edges[1:] + self.x_edges[:-1]) / 2

    @property
    def dx(self):
        return jnp.diff(self.x_edges)

    def max_slope_rad(self, margin_rad: float = 0.25):
        """The steepest initial bed slope between cell centres plus `margin_rad` (erosion
        can steepen the bed locally), capped at 85 deg: the slope range a run tabulates
        its entrainment rate over (:class:`jaxflow.RateTable`)."""
        steepest = jnp.arctan(jnp.max(jnp.abs(jnp.diff(self.z0) / jnp.diff(self.x_centres))))
        return jnp.minimum(steepest + margin_rad, jnp.deg2rad(85.0))

    @property
    def variable_width(self) -> bool:
        return jnp.ndim(self.width_m) > 0

    @classmethod
    def from_profile(
        cls,
        x_m: Sequence[float],
        z_m: Sequence[float],
        *,
        cell_size_m: float,
        erodible_zones: Sequence[tuple[float, float, float]] = (),
        width_m: float | tuple[Sequence[float], Sequence[float]] = 1.0,
        extend_m: float = 0.0,
    ) -> FlowPath:
        """Cells of size ~`cell_size_m` on the polyline (x_m, z_m) (x strictly increasing).

        `erodible_zones`: (x_start, x_end, layer_thickness_m) - below the layer the bed is
        rigid. `width_m`: a constant, or (x, W) points interpolated linearly.
        `extend_m`: a flat run-out appended after the last point.
        """
        x = np.asarray(x_m, dtype=float)
        z = np.asarray(z_m, dtype=float)
        if x.ndim != 1 or x.shape != z.shape or x.size < 2:
            raise ValueError("profile x_m and z_m must be 1D of equal length >= 2")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(z))):
            raise ValueError("profile x_m and z_m must be finite")
        check.increasing("x_m", x)
        check.positive("cell_size_m", cell_size_m)
        check.nonnegative("extend_m", extend_m)
        if extend_m > 0:
            x = np.append(x, x[-1] + extend_m)
            z = np.append(z, z[-1])
        n = max(int(np.ceil((x[-1] - x[0]) / cell_size_m)), 2)
        edges = np.linspace(x[0], x[-1], n + 1)
        centres = (edges[1:] + edges[:-1]) / 2
        z0 = np.interp(centres, x, z)
        depth = np.zeros_like(z0)
        for k, zone in enumerate(erodible_zones):
            if len(zone) != 3:
                raise ValueError(f"erodible_zones[{k}] must be (x_start, x_end, thickness_m)")
            a, b, t = map(float, zone)
            check.nonnegative(f"erodible_zones[{k}] thickness_m", t)
            if not b > a:
                raise ValueError(f"erodible_zones[{k}]: x_end must exceed x_start")
            inside = (centres >= a) & (centres <= b)
            depth = np.where(inside, np.maximum(depth, t), depth)
        if np.ndim(width_m) == 0:
            check.positive("width_m", width_m)
            w = jnp.asarray(float(width_m))
        else:
            wx, ww = (np.asarray(v, dtype=float) for v in width_m)
            check.positive("width_m", ww)
            w = jnp.asarray(np.interp(centres, wx, ww))
        return cls(jnp.asarray(edges), jnp.asarray(z0), jnp.asarray(z0 - depth), w)


def _cell_coordinate(path: FlowPath, x):
    """x in cell units from the first edge, (x - x_0) / dx: the cells are uniform
    (`FlowPath.from_profile`), so a lookup is index arithmetic, not a search."""
    n = path.z0.shape[0]
    return (x - path.x_edges[0]) * (n / (path.x_edges[-1] - path.x_edges[0]))


def _lerp_uniform(q, fp, lo, hi):
    """Linear interpolation of `fp` given at unit spacing (node j at q = j), q clipped to
    [lo, hi] first; between the clip and the end nodes the end segments are extended."""
    q = jnp.clip(q, lo, hi)
    i = jnp.clip(jnp.floor(q), 0, fp.shape[0] - 2).astype(jnp.int32)
    return fp[i] + (q - i) * (fp[i + 1] - fp[i])


def bed_elevation(path: FlowPath, z_cells, x):
    """z of the current bed at horizontal positions x: linear between cell centres,
    extrapolated linearly over the half cells at both ends, flat beyond the end edges."""
    q = _cell_coordinate(path, x) - 0.5  # centre j at q = j
    return _lerp_uniform(q, z_cells, -0.5, z_cells.shape[0] - 0.5)


def width_at(path: FlowPath, x):
    """Channel width at x: linear between cell centres, held beyond them (a scalar when the
    width is constant: no interpolation compiled)."""
    if not path.variable_width:
        return path.width_m
    q = _cell_coordinate(path, x) - 0.5
    return _lerp_uniform(q, path.width_m, 0.0, path.width_m.shape[0] - 1.0)
