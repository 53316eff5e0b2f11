"""The ``ds.paintscan`` accessor and the products under it, on a finished archive opened with plain xarray.

Expected values are computed here from the stored arrays with NumPy (pixel centres at ``index * pitch``),
not through the functions under test.
"""

import numpy as np
import pytest
import xarray as xr
import yaml

import paintscan_dask  # noqa: F401  (registers the accessor)
from paintscan_dask import open_archive, products
from paintscan_dask.errors import ArchiveError, PaintscanError


@pytest.fixture(scope="module")
def ds(full_run):
    return xr.open_zarr(full_run.archive)


@pytest.fixture(scope="module")
def reflectance(ds):
    return ds.reflectance.values


def test_spectrum_at_a_pixel_and_over_a_spot(ds, reflectance):
    pitch = float(ds.attrs["pixel_pitch_mm"])
    row, col = 140, 211  # in the last chunk row but one, the last chunk column (131 px chunks)
    at = ds.paintscan.spectrum(x_mm=col * pitch, y_mm=row * pitch)
    np.testing.assert_array_equal(at.values, reflectance[:, row, col])
    assert at.dims == ("wavelength",) and at.attrs["units"] == "1"

    x, y, radius = (col + 0.3) * pitch, (row - 0.2) * pitch, 2.5 * pitch
    rr, cc = np.mgrid[0:ds.sizes["y"], 0:ds.sizes["x"]]
    inside = (cc * pitch - x) ** 2 + (rr * pitch - y) ** 2 <= radius ** 2
    expected = reflectance[:, inside].astype(np.float64).mean(axis=1)
    np.testing.assert_allclose(ds.paintscan.spectrum(x, y, radius_mm=radius).values, expected, rtol=1e-6)


def test_a_point_outside_the_painting_frame_is_refused(ds):
    with pytest.raises(PaintscanError, match="outside the painting frame"):
        ds.paintscan.spectrum(x_mm=-1.0, y_mm=1.0)


def test_band_is_a_sample_or_interpolated_between_two(ds, reflectance):
    np.testing.assert_array_equal(ds.paintscan.band(550).values, reflectance[30])
    between = ds.paintscan.band(551.0).values
    np.testing.assert_allclose(between, 0.8 * reflectance[30] + 0.2 * reflectance[31], rtol=1e-6, atol=1e-7)
    with pytest.raises(PaintscanError, match="outside"):
        ds.paintscan.band(380)


def test_height_profile_is_bilinear_between_pixel_centres(ds):
    pitch = float(ds.attrs["pixel_pitch_mm"])
    height = ds.height.values.astype(np.float64)
    along_row = ds.paintscan.height_profile((3 * pitch, 200 * pitch), (290 * pitch, 200 * pitch))
    np.testing.assert_allclose(along_row.values, height[200, 3:291], rtol=1e-6)
    np.testing.assert_allclose(along_row.distance.values, (np.arange(3, 291) - 3) * pitch, atol=1e-9)

    diagonal = ds.paintscan.height_profile((10.5 * pitch, 20.5 * pitch), (12.5 * pitch, 22.5 * pitch), step_mm=np.hypot(pitch, pitch))
    middle = height[20:22, 10:12].mean()
    np.testing.assert_allclose(diagonal.values[0], middle, rtol=1e-6)


def test_points_as_a_dataset(ds):
    spectro = ds.paintscan.points("spectro")
    assert spectro.sizes == {"point": ds.sizes["spectro_point"], "wavelength": 61}
    assert spectro.point.values[0] == 1 and spectro.x.attrs["units"] == "mm"
    np.testing.assert_array_equal(spectro.measured.values, ds.spectro_reflectance.values)
    first = ds.paintscan.spectrum(float(spectro.x[0]), float(spectro.y[0]),
                                  radius_mm=float(ds.spectro_reflectance.attrs.get("spot_radius_mm", 0.5)))
    np.testing.assert_allclose(spectro.estimated.values[0], first.values)

    laser = ds.paintscan.points("laser")
    np.testing.assert_array_equal(laser.measured.values, ds.laser_height.values)
    pitch = float(ds.attrs["pixel_pitch_mm"])
    c, r = float(laser.x[0]) / pitch, float(laser.y[0]) / pitch
    c0, r0 = int(c), int(r)
    h = ds.height.values[r0:r0 + 2, c0:c0 + 2].astype(np.float64)
    fc, fr = c - c0, r - r0
    expected = (h[0, 0] * (1 - fc) + h[0, 1] * fc) * (1 - fr) + (h[1, 0] * (1 - fc) + h[1, 1] * fc) * fr
    assert laser.estimated.values[0] == pytest.approx(expected, rel=1e-6)
    with pytest.raises(PaintscanError, match="choose one of"):
        ds.paintscan.points("raman")


def test_colour_agrees_with_the_stored_srgb_preview(ds):
    srgb = ds.paintscan.colour().values
    stored = ds.rgb.values / 255.0
    covered = np.isfinite(srgb).all(axis=-1)
    assert covered.mean() > 0.9
    assert np.abs(srgb[covered] - stored[covered]).max() <= 0.5 / 255 + 1e-6
    lab = ds.paintscan.colour(illuminant="A", space="Lab")
    assert list(lab.colour_channel.values) == ["L", "a", "b"] and lab.attrs["illuminant"] == "A"
    assert 0 < float(lab.sel(colour_channel="L").mean()) < 100


def test_normal_map_conventions(ds):
    normal = ds.normal.values
    down, up = ds.paintscan.normal_map().values, ds.paintscan.normal_map(y_up=True).values
    np.testing.assert_allclose(down, np.moveaxis((normal + 1) / 2, 0, -1), atol=1e-7)
    np.testing.assert_allclose(up[..., 1], 1 - down[..., 1], atol=1e-6)


def test_area_mean_ignores_nan_and_keeps_partial_edge_blocks():
    values = np.arange(7 * 5, dtype=np.float64).reshape(7, 5)
    values[0, 0] = np.nan
    data = xr.DataArray(values, dims=("y", "x"), coords={"y": np.arange(7) * 0.1, "x": np.arange(5) * 0.1})
    reduced = products.area_mean(data, 3)
    assert reduced.shape == (3, 2)
    assert reduced.values[0, 0] == pytest.approx(np.nanmean(values[:3, :3]))
    assert reduced.values[2, 1] == pytest.approx(values[6, 3:].mean())  # a 1 x 2 px corner block
    np.testing.assert_allclose(reduced.x.values, [0.1, 0.35])


def test_painting_extent_is_covered_by_every_direction_and_nearly_largest(ds):
    x0, y0, x1, y1 = products.painting_extent(ds)
    covered = products.covered_by_all(ds)
    pitch = float(ds.attrs["pixel_pitch_mm"])
    rows = slice(int(round(y0 / pitch)), int(round(y1 / pitch)) + 1)
    cols = slice(int(round(x0 / pitch)), int(round(x1 / pitch)) + 1)
    assert covered[rows, cols].all()
    assert not covered.all()  # rotated scans leave the corners of the frame uncovered
    for grown in ((rows.start - 2, rows.stop, cols.start, cols.stop), (rows.start, rows.stop + 2, cols.start, cols.stop),
                  (rows.start, rows.stop, cols.start - 2, cols.stop), (rows.start, rows.stop, cols.start, cols.stop + 2)):
        r0, r1, c0, c1 = grown
        assert not covered[max(r0, 0):r1, max(c0, 0):c1].all() or r0 < 0 or c0 < 0 \
            or r1 > covered.shape[0] or c1 > covered.shape[1]


def test_select_region_refuses_an_empty_region(ds):
    part = products.select_region(ds, (1.0, 2.0, 3.0, 2.5))
    assert float(part.x.min()) >= 1.0 and float(part.y.max()) <= 2.5
    with pytest.raises(PaintscanError, match="holds no pixel"):
        products.select_region(ds, (100.0, 100.0, 101.0, 101.0))


def test_open_archive_finds_a_catalog_name_beside_a_folder_of_that_name(full_run, tmp_path, monkeypatch):
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "archive.zarr").symlink_to(full_run.archive)
    (tmp_path / "catalog.yaml").write_text(yaml.safe_dump({"demo": {"archive": "demo/archive.zarr"}}))
    monkeypatch.chdir(tmp_path)
    assert open_archive("demo").sizes["y"] == 263
    (tmp_path / "catalog.yaml").write_text(yaml.safe_dump({"other": {"archive": "demo/archive.zarr"}}))
    with pytest.raises(ArchiveError, match="demo: not an archive"):
        open_archive("demo")


def test_render_in_memory_is_the_rendered_file_and_export_writes_a_readable_file(ds, tmp_path):
    import tifffile

    region = (2.0, 3.0, 6.0, 6.5)
    image = ds.paintscan.render(region_mm=region, scale=2, incidence_deg=70.0)
    done = ds.paintscan.render(tmp_path / "r.tif", region_mm=region, scale=2, incidence_deg=70.0)
    codes = tifffile.imread(tmp_path / "r.tif")
    assert codes.shape == image.shape == (*done["shape"], 3)
    assert np.abs(codes / 65535.0 - np.nan_to_num(image.values)).max() <= 0.5 / 65535 + 1e-7
    part = products.select_region(ds, region)
    assert float(image.x[0]) == pytest.approx(float(part.x[:2].mean()))
    height = tifffile.imread(ds.paintscan.export("height", tmp_path / "h.tif", region_mm=region))
    np.testing.assert_array_equal(height, part.height.values)
