"""`jaxflow profile`: profiles and channel widths from rasters this test writes, against
their analytic elevations and widths, and every refusal."""

import json
import math

import numpy as np
import pytest
import rasterio  # the gis extra, which the test extra installs: no skip
from rasterio.transform import from_origin

from jaxflow import scene as sc
from jaxflow.cli import main
from jaxflow.gis import GisError, profile_from_dem

CRS = "EPSG:32633"  # UTM 33N, metres
CELL = 5.0
X0, Y0 = 500000.0, 4000000.0  # upper-left corner
NX, NY = 80, 60  # 400 m x 300 m


def _centres():
    x = X0 + CELL * (np.arange(NX) + 0.5)
    y = Y0 - CELL * (np.arange(NY) + 0.5)
    return np.meshgrid(x, y)


def _write_dem(path, z, driver="GTiff", crs=CRS, nodata=None):
    profile = {"driver": driver, "height": z.shape[0], "width": z.shape[1], "count": 1,
               "dtype": "float64", "crs": crs, "transform": from_origin(X0, Y0, CELL, CELL)}
    if nodata is not None:
        profile["nodata"] = nodata
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(z, 1)
    return path


def plane(x, y):
    return 1000.0 - 0.4 * (x - X0) + 0.1 * (Y0 - y)


K = 0.01  # valley curvature (1/m)
YV = Y0 - 150.0  # valley axis


def valley(x, y):
    return 800.0 - 0.2 * (x - X0) + K * (y - YV) ** 2


def _geojson(path, geom, crs=CRS):
    data = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": geom}]}
    if crs:
        data["crs"] = {"type": "name", "properties": {"name": crs}}
    path.write_text(json.dumps(data))
    return path


def test_plane_profile_is_exact_along_a_bending_line(tmp_path):
    """Bilinear interpolation reproduces a plane; x_m is the distance along the line (two
    segments), sampled every S m from the first vertex and at the last."""
    xc, yc = _centres()
    dem = _write_dem(tmp_path / "plane.tif", plane(xc, yc))
    a, b, c = (X0 + 20, Y0 - 40), (X0 + 200, Y0 - 100), (X0 + 380, Y0 - 250)
    line = _geojson(tmp_path / "line.geojson", {"type": "LineString", "coordinates": [a, b, c]})
    prof = profile_from_dem(dem, line=line, spacing_m=7.0)
    length = math.dist(a, b) + math.dist(b, c)
    assert prof.x_m[0] == 0 and prof.x_m[-1] == pytest.approx(length)
    np.testing.assert_allclose(np.diff(prof.x_m)[:-1], 7.0)
    np.testing.assert_allclose(prof.z_m, plane(prof.points[:, 0], prof.points[:, 1]),
                               atol=1e-9)
    np.testing.assert_allclose(prof.points[-1], c)


def test_parabolic_valley_within_the_bilinear_error(tmp_path):
    """An ESRI ASCII grid (AvaFrame's format) of a parabolic valley: along its axis the
    profile is the axis's line; across it the error is at most f'' h^2 / 8 = K h^2 / 4
    (linear interpolation of f = K y^2 between cell centres h apart), and attained."""
    xc, yc = _centres()
    dem = _write_dem(tmp_path / "valley.asc", valley(xc, yc), driver="AAIGrid")
    across = profile_from_dem(dem, points=[(X0 + 101.0, Y0 - 10.0), (X0 + 101.0, Y0 - 290.0)],
                              spacing_m=3.3)
    err = across.z_m - valley(across.points[:, 0], across.points[:, 1])
    assert np.all(err >= -1e-9) and np.abs(err).max() <= K * CELL**2 / 4 + 1e-9
    assert np.abs(err).max() > 0.5 * K * CELL**2 / 4  # the bound is attained, not loose
    along = profile_from_dem(dem, points=[(X0 + 10.0, YV), (X0 + 390.0, YV)], spacing_m=10.0)
    np.testing.assert_allclose(along.z_m, valley(along.points[:, 0], YV), atol=K * CELL**2 / 4)


def test_channel_width_of_a_rotated_rectangle_and_a_widening_channel(tmp_path):
    xc, yc = _centres()
    dem = _write_dem(tmp_path / "plane.tif", plane(xc, yc))
    a, b = np.array([X0 + 50, Y0 - 250]), np.array([X0 + 350, Y0 - 50])
    t = (b - a) / np.linalg.norm(b - a)
    n = np.array([-t[1], t[0]])
    # a 30 m wide rectangle around the line, longer than it
    rect = [a - 20 * t - 15 * n, b + 20 * t - 15 * n, b + 20 * t + 15 * n, a - 20 * t + 15 * n]
    poly = _geojson(tmp_path / "rect.geojson", {"type": "Polygon", "coordinates": [
        [list(map(float, p)) for p in rect + rect[:1]]]})
    line = _geojson(tmp_path / "l.geojson", {"type": "LineString",
                                             "coordinates": [a.tolist(), b.tolist()]})
    prof = profile_from_dem(dem, line=line, spacing_m=20.0, channel=poly)
    np.testing.assert_allclose(prof.width_m, 30.0, rtol=1e-9)
    # a channel widening linearly, half width 5 m 20 m before a to 25 m 20 m past b
    span = np.linalg.norm(b - a) + 40
    a0, b0 = a - 20 * t, b + 20 * t
    trap = [a0 - 5 * n, b0 - 25 * n, b0 + 25 * n, a0 + 5 * n]
    poly2 = _geojson(tmp_path / "trap.geojson", {"type": "Polygon", "coordinates": [
        [list(map(float, p)) for p in trap + trap[:1]]]})
    prof = profile_from_dem(dem, line=line, spacing_m=20.0, channel=poly2)
    np.testing.assert_allclose(prof.width_m, 10 + 40 * (prof.x_m + 20) / span, rtol=1e-9)


def test_cli_writes_a_profile_a_scene_runs_on(tmp_path):
    """`jaxflow profile` -> profile.csv with x_m,z_m,width_m, which a scene takes as its
    [profile] csv and [width] csv."""
    xc, yc = _centres()
    dem = _write_dem(tmp_path / "plane.tif", plane(xc, yc))
    a, b = [X0 + 10, Y0 - 150], [X0 + 390, Y0 - 150]
    line = _geojson(tmp_path / "l.geojson", {"type": "LineString", "coordinates": [a, b]})
    rect = [[X0, Y0 - 170], [X0 + 400, Y0 - 170], [X0 + 400, Y0 - 130], [X0, Y0 - 130]]
    poly = _geojson(tmp_path / "c.geojson", {"type": "Polygon", "coordinates": [rect + rect[:1]]})
    out = tmp_path / "profile.csv"
    assert main(["profile", str(dem), "--line", str(line), "--out", str(out), "--spacing-m",
                 "20", "--channel", str(poly)]) == 0
    rows = out.read_text().splitlines()
    assert rows[0] == "x_m,z_m,width_m" and len(rows) == 1 + 20
    scene = tmp_path / "s.toml"
    scene.write_text(f"""
[scene]
name = "from_dem"
reconstructed_profile = false
[profile]
csv = "{out.name}"
cell_size_m = 5.0
[width]
csv = "{out.name}"
[source]
x_start_m = 10.0
x_end_m = 60.0
volume_m3 = 1000.0
n_slices = 6
[material]
unit_weight_knm3 = 20.0
internal_friction_deg = 30.0
[basal]
friction_deg = 15.0
""")
    s = sc.load(scene)
    assert s.data["profile"]["x_m"][-1] == pytest.approx(380.0)
    np.testing.assert_allclose(s.data["width"]["widths_m"], 40.0)


def test_refusals_name_the_problem_and_write_nothing(tmp_path, capsys):
    xc, yc = _centres()
    z = plane(xc, yc)
    dem = _write_dem(tmp_path / "plane.tif", z)
    inside = [[X0 + 10, Y0 - 10], [X0 + 100, Y0 - 100]]
    out = tmp_path / "p.csv"

    def refused(argv, message):
        assert main(["profile", str(dem), "--out", str(out)] + argv) == 2
        assert message in capsys.readouterr().err
        assert not out.exists()

    leaving = _geojson(tmp_path / "out.geojson", {"type": "LineString", "coordinates": [
        [X0 + 10, Y0 - 10], [X0 + 500, Y0 - 10]]})
    refused(["--line", str(leaving)], "leaves the raster")
    wgs84 = _geojson(tmp_path / "wgs.geojson", {"type": "LineString", "coordinates": inside},
                     crs=None)  # no crs member: WGS 84 by RFC 7946
    refused(["--line", str(wgs84)], "is not the DEM's")
    refused(["--points", f"{X0 + 10},{Y0 - 10} {X0 + 12},{Y0 - 10}", "--spacing-m", "5"],
            "shorter than two samples")
    refused(["--points", "1,2,3 4,5"], "is not x,y")
    holey = z.copy()
    holey[10, 10] = -9999.0
    dem2 = _write_dem(tmp_path / "holey.tif", holey, nodata=-9999.0)
    assert main(["profile", str(dem2), "--out", str(out), "--points",
                 f"{X0 + 10},{Y0 - 52} {X0 + 100},{Y0 - 52}"]) == 2
    assert "nodata cell under the line" in capsys.readouterr().err and not out.exists()
    geo = _write_dem(tmp_path / "geo.tif", z, crs="EPSG:4326")
    with pytest.raises(GisError, match="in degrees"):
        profile_from_dem(geo, points=inside)
    far = _geojson(tmp_path / "far.geojson", {"type": "Polygon", "coordinates": [
        [[X0, Y0], [X0 + 5, Y0], [X0 + 5, Y0 - 5], [X0, Y0]]]})
    refused(["--points", " ".join(f"{x},{y}" for x, y in inside), "--channel", str(far)],
            "outside the channel polygon")
