"""Profiles from a DEM: elevations sampled along a line, and a channel's width across it.

`jaxflow profile DEM --line LINE --out profile.csv` (the optional extra
`pip install "jaxflow[gis]"`: rasterio reads any raster GDAL reads, shapely does the
geometry, pyproj compares coordinate reference systems). The line is sampled every
`spacing_m` metres of its length from its first vertex, and at its last vertex; each
sample's elevation is the bilinear interpolation of the four cell centres around it (a
sample in the outer half cell of the raster takes the edge cells). The CSV's `x_m` is the
horizontal distance along the line, so a bending line unrolls into the 2D profile the
slice model runs on (thesis Ch. 5: a profile along the flow path). With a channel polygon,
the width at each sample is the length of the polygon's cross-section through the sample,
perpendicular to the line there (the piece that holds the sample).

Refused, with nothing written: a line leaving the raster, a nodata or NaN cell under the
line, a line whose coordinate reference system differs from the DEM's, a DEM in degrees,
a line shorter than two samples, a sample outside the channel polygon.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class GisError(ValueError):
    """A refused DEM, line or polygon: names the file and the problem."""


def _require():
    try:
        import pyproj  # noqa: F401
        import rasterio  # noqa: F401
        import shapely  # noqa: F401
    except ImportError as err:
        raise GisError(f"jaxflow profile needs the GIS extra ({err.name} is missing): "
                       'pip install "jaxflow[gis]"') from None


@dataclass
class Profile:
    x_m: np.ndarray  # horizontal distance along the line from its first vertex
    z_m: np.ndarray
    width_m: np.ndarray | None = None
    points: np.ndarray | None = None  # (n, 2) map coordinates of the samples

    def write_csv(self, path: str | Path) -> None:
        cols = [("x_m", self.x_m), ("z_m", self.z_m)] + (
            [("width_m", self.width_m)] if self.width_m is not None else [])
        lines = [",".join(n for n, _ in cols)]
        lines += [",".join(f"{c[i]:.6f}" for _, c in cols) for i in range(len(self.x_m))]
        Path(path).write_text("\n".join(lines) + "\n")


def parse_points(text: str) -> list[tuple[float, float]]:
    """'x1,y1 x2,y2 ...' -> [(x1, y1), ...] (coordinates in the DEM's CRS)."""
    pts = []
    for item in text.split():
        parts = item.split(",")
        try:
            if len(parts) != 2:
                raise ValueError
            pts.append((float(parts[0]), float(parts[1])))
        except ValueError:
            raise GisError(f"--points: '{item}' is not x,y (expected 'x1,y1 x2,y2 ...')") \
                from None
    if len(pts) < 2:
        raise GisError("--points: a line needs at least two points")
    return pts


def read_geojson(path: str | Path, kinds: tuple[str, ...], what: str):
    """The first geometry of one of `kinds` in a GeoJSON file (FeatureCollection, Feature
    or bare geometry) as a shapely geometry, and the file's CRS: its `crs` member where it
    has one, else WGS 84 as RFC 7946 defines it."""
    import pyproj
    from shapely.geometry import shape

    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise GisError(f"{what} {path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise GisError(f"{what} {path}: not valid JSON ({err})") from None
    geoms = []
    if isinstance(data, dict) and data.get("type") == "FeatureCollection":
        geoms = [f.get("geometry") for f in data.get("features", []) if isinstance(f, dict)]
    elif isinstance(data, dict) and data.get("type") == "Feature":
        geoms = [data.get("geometry")]
    elif isinstance(data, dict):
        geoms = [data]
    geoms = [g for g in geoms if isinstance(g, dict) and g.get("type") in kinds]
    if not geoms:
        raise GisError(f"{what} {path}: no {' or '.join(kinds)} in the file")
    try:
        geom = shape(geoms[0])
    except Exception as err:  # shapely raises several types for malformed coordinates
        raise GisError(f"{what} {path}: malformed {geoms[0]['type']} ({err})") from None
    crs_member = data.get("crs") if isinstance(data, dict) else None
    name = (crs_member or {}).get("properties", {}).get("name") if isinstance(
        crs_member, dict) else None
    try:
        crs = pyproj.CRS.from_user_input(name) if name else pyproj.CRS.from_epsg(4326)
    except pyproj.exceptions.CRSError as err:
        raise GisError(f"{what} {path}: unknown crs '{name}' ({err})") from None
    return geom, crs


def _check_crs(dem_crs, crs, what: str, dem: str) -> None:
    import pyproj

    if dem_crs is None:
        raise GisError(f"DEM {dem}: the raster states no coordinate reference system")
    dem_crs = pyproj.CRS.from_user_input(dem_crs)
    if not dem_crs.equals(crs, ignore_axis_order=True):
        raise GisError(f"{what}: its coordinate reference system ({crs.name}) is not the "
                       f"DEM's ({dem_crs.name}); reproject it into the DEM's CRS (a GeoJSON "
                       "without a 'crs' member is WGS 84 by RFC 7946)")


def _stations(line, spacing_m: float, what: str) -> np.ndarray:
    length = line.length
    if not spacing_m > 0:
        raise GisError(f"--spacing-m must be > 0, got {spacing_m:g}")
    if length < spacing_m:
        raise GisError(f"{what}: {length:.3g} m long, shorter than two samples "
                       f"{spacing_m:g} m apart")
    s = np.arange(0.0, length, spacing_m)
    if length - s[-1] > 1e-9 * length:
        s = np.append(s, length)
    return s


def _bilinear(src, pts: np.ndarray, s: np.ndarray, dem: str) -> np.ndarray:
    """Elevations at map points `pts` (n, 2) by bilinear interpolation of cell centres;
    refuses a point outside the raster or a stencil cell with nodata (or NaN)."""
    from rasterio.windows import Window

    inv = ~src.transform
    cols, rows = (np.asarray(a) for a in inv @ (pts[:, 0], pts[:, 1]))
    outside = (cols < 0) | (rows < 0) | (cols > src.width) | (rows > src.height)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise GisError(f"DEM {dem}: the line leaves the raster at ({pts[i, 0]:.2f}, "
                       f"{pts[i, 1]:.2f}), {s[i]:.1f} m along it")
    # cell-centre coordinates, clamped to the edge centres in the outer half cell
    fc = np.clip(cols - 0.5, 0, src.width - 1)
    fr = np.clip(rows - 0.5, 0, src.height - 1)
    c0 = np.minimum(np.floor(fc).astype(int), max(src.width - 2, 0))
    r0 = np.minimum(np.floor(fr).astype(int), max(src.height - 2, 0))
    c_lo, r_lo = int(c0.min()), int(r0.min())
    c_hi = min(int(c0.max()) + 2, src.width)
    r_hi = min(int(r0.max()) + 2, src.height)
    block = src.read(1, window=Window(c_lo, r_lo, c_hi - c_lo, r_hi - r_lo)).astype(float)
    bad = ~np.isfinite(block)
    if src.nodata is not None:
        bad |= block == src.nodata
    tc, tr = fc - c0, fr - r0
    z = np.zeros(len(pts))
    for dr, dc, w in ((0, 0, (1 - tr) * (1 - tc)), (0, 1, (1 - tr) * tc),
                      (1, 0, tr * (1 - tc)), (1, 1, tr * tc)):
        r = np.minimum(r0 + dr, src.height - 1) - r_lo
        c = np.minimum(c0 + dc, src.width - 1) - c_lo
        hit = bad[r, c] & (w > 0)
        if hit.any():
            i = int(np.flatnonzero(hit)[0])
            raise GisError(f"DEM {dem}: a nodata cell under the line at ({pts[i, 0]:.2f}, "
                           f"{pts[i, 1]:.2f}), {s[i]:.1f} m along it")
        z += w * np.where(bad[r, c], 0.0, block[r, c])
    return z


def _widths(line, channel, s: np.ndarray, pts: np.ndarray, spacing_m: float,
            what: str) -> np.ndarray:
    from shapely import line_merge
    from shapely.geometry import LineString, Point

    reach = 2 * math.hypot(*(np.subtract(channel.bounds[2:], channel.bounds[:2]))) + 1
    out = np.zeros(len(s))
    for i, (si, (x, y)) in enumerate(zip(s, pts, strict=True)):
        a = np.asarray(line.interpolate(max(si - spacing_m / 2, 0)).coords[0])
        b = np.asarray(line.interpolate(min(si + spacing_m / 2, line.length)).coords[0])
        t = (b - a) / np.linalg.norm(b - a)
        n = np.array([-t[1], t[0]])
        cut = LineString([(x - reach * n[0], y - reach * n[1]),
                          (x + reach * n[0], y + reach * n[1])]).intersection(channel)
        here = Point(x, y)
        if cut.geom_type == "MultiLineString":
            cut = line_merge(cut)  # pieces that meet (at a sample on the boundary) join
        pieces = getattr(cut, "geoms", [cut])
        inside = [g for g in pieces if g.length > 0 and g.distance(here) < 1e-6 * reach]
        if not inside:
            raise GisError(f"{what}: the sample at ({x:.2f}, {y:.2f}), {si:.1f} m along the "
                           "line, lies outside the channel polygon")
        out[i] = inside[0].length
    return out


def profile_from_dem(dem: str | Path, *, line: str | Path | None = None,
                     points: Sequence[Sequence[float]] | None = None, spacing_m: float = 10.0,
                     channel: str | Path | None = None) -> Profile:
    """The profile along `line` (a GeoJSON LineString file) or `points` (in the DEM's CRS),
    sampled every `spacing_m` metres; with `channel` (a GeoJSON Polygon file), the width
    column. See the module docstring for the rules and the refusals."""
    _require()
    import rasterio
    from rasterio.errors import RasterioIOError
    from shapely.geometry import LineString

    if (line is None) == (points is None):
        raise GisError("give either --line LINE.geojson or --points 'x1,y1 x2,y2 ...'")
    try:
        src = rasterio.open(dem)
    except RasterioIOError as err:
        raise GisError(f"DEM {dem}: cannot be read as a raster ({err})") from None
    with src:
        if src.crs is not None and src.crs.is_geographic:
            raise GisError(f"DEM {dem}: its CRS ({src.crs}) is in degrees; the profile needs "
                           "metres (reproject the DEM to a projected CRS)")
        if line is not None:
            geom, crs = read_geojson(line, ("LineString",), "--line")
            _check_crs(src.crs, crs, f"--line {line}", str(dem))
            what = f"--line {line}"
        else:
            geom, what = LineString(points), "--points"
        s = _stations(geom, spacing_m, what)
        pts = np.array([geom.interpolate(d).coords[0][:2] for d in s])
        z = _bilinear(src, pts, s, str(dem))
        width = None
        if channel is not None:
            poly, crs = read_geojson(channel, ("Polygon", "MultiPolygon"), "--channel")
            _check_crs(src.crs, crs, f"--channel {channel}", str(dem))
            width = _widths(geom, poly, s, pts, spacing_m, f"--channel {channel}")
    return Profile(s, z, width, pts)
