"""`paintscan render`: the Cook-Torrance kernel against hand-computed values, cast shadows of a step, and
renders of the simulated painting (tiled = whole, region = crop, scale = block mean, PNG = TIFF), read back
by tifffile and Pillow."""

from __future__ import annotations

import json
import subprocess

import colour
import numpy as np
import pytest
import tifffile
import xarray as xr
from PIL import Image

from conftest import paintscan_command
from paintscan_dask.errors import PaintscanError
from paintscan_dask.kernels.cast_shadow import shadow_reach_px, shadow_rise_um
from paintscan_dask.kernels.cook_torrance import cook_torrance_specular, fresnel_dielectric
from paintscan_dask.kernels.rendering import cook_torrance_xyz, render_tile
from paintscan_dask.model.colour import spectrum_xyz_weights, xyz_weights
from paintscan_dask.model.conventions import light_vector
from paintscan_dask.render import Scene, illuminant_power, plan_render, render

FLAT = np.array([0.0, 0.0, 1.0])


def flat_normals(rows, cols):
    return np.broadcast_to(FLAT[:, None, None], (3, rows, cols)).copy()


def test_flat_white_lambertian_gives_cos_incidence_times_the_illuminant_white():
    # by hand: X = cos(i) sum E xbar / sum E ybar, Y = cos(i), Z likewise; E and the CMFs straight from colour
    shape = colour.SpectralShape(400, 700, 5)
    e = colour.SDS_ILLUMINANTS["D65"].copy().align(shape).values
    cmf = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape).values
    expected = np.cos(np.deg2rad(60)) * (e @ cmf) / (e @ cmf[:, 1])
    xyz = render_tile(np.ones((61, 4, 5)), np.zeros((4, 5)), (0, 0), pitch_mm=0.05, weights=xyz_weights("D65"),
                      light=light_vector(30, 60), specular_ratio=0.0)
    np.testing.assert_allclose(xyz, np.broadcast_to(expected[:, None, None], xyz.shape), rtol=1e-12)
    chromaticity = expected[:2] / expected.sum()
    np.testing.assert_allclose(chromaticity, [0.3127, 0.3290], atol=3e-3)  # D65's white point, 400-700 nm only


def test_csv_illuminant_of_flat_power_is_cie_illuminant_e(tmp_path):
    csv = tmp_path / "flat.csv"
    csv.write_text("wavelength_nm,power\n380,2.0\n780,2.0\n")
    np.testing.assert_allclose(spectrum_xyz_weights(illuminant_power(str(csv))), xyz_weights("E"), rtol=1e-12)
    (tmp_path / "bad.csv").write_text("nm,power\n380,2.0\n780,2.0\n")
    with pytest.raises(PaintscanError, match="bad.csv: header must be wavelength_nm,power"):
        illuminant_power(str(tmp_path / "bad.csv"))


@pytest.mark.parametrize("n", [1.33, 1.5, 2.5])
def test_fresnel_at_normal_incidence(n):
    expected = ((n - 1) / (n + 1)) ** 2
    assert fresnel_dielectric(1.0, n) == pytest.approx(expected, rel=1e-12)
    # lit and seen from straight above: h = n, so D = 1 / (pi m^2), G = 1 and the factor is F D
    m = 0.06
    spec = cook_torrance_specular(flat_normals(1, 1), FLAT, view=FLAT, m=m, ior=n)
    assert spec[0, 0] == pytest.approx(expected / (np.pi * m**2), rel=1e-12)


def test_specular_peak_in_the_mirror_direction():
    m, n, ratio, incidence = 0.06, 2.5, 76.9, 40.0
    c = np.cos(np.deg2rad(incidence))
    g = np.sqrt(n**2 + c**2 - 1)
    f = (g - c) ** 2 / (2 * (g + c) ** 2) * (1 + (c * (g + c) - 1) ** 2 / (c * (g - c) + 1) ** 2)
    peak = ratio * f / (np.pi * m**2) / c  # h = n: D = 1 / (pi m^2), G = min(1, 2 cos i / cos i) = 1

    def y_seen_from(azimuth, view_incidence):
        xyz = cook_torrance_xyz(np.zeros((61, 1, 1)), flat_normals(1, 1), xyz_weights("D65"),
                                light=light_vector(0, incidence), view=light_vector(azimuth, view_incidence),
                                roughness=m, fresnel_index=n, specular_ratio=ratio)
        return xyz[1, 0, 0]

    assert y_seen_from(180, incidence) == pytest.approx(peak, rel=1e-10)
    for offset in (0.5, 3.0):  # across the plane of incidence the mirror direction is the peak
        assert y_seen_from(180 - offset, incidence) < peak and y_seen_from(180 + offset, incidence) < peak
    # in it, F rising and 1 / (n . v) shift the peak a little toward grazing (Cook-Torrance's off-specular peak)
    views = np.arange(30.0, 50.0, 0.05)
    brightest = views[np.argmax([y_seen_from(180, v) for v in views])]
    assert incidence < brightest < incidence + 0.5


def test_shadow_of_a_step_has_its_length():
    pitch_mm, incidence = 0.05, 60.0
    rise = shadow_rise_um(pitch_um=50.0, incidence_deg=incidence)
    step = 7.5 * rise  # the shadow reaches 7.5 px past the step: 7 whole pixels
    height = np.zeros((3, 40))
    height[:, 20:] = step
    halo = shadow_reach_px(step, pitch_um=50.0, incidence_deg=incidence)
    assert halo == 8
    lit = np.cos(np.deg2rad(incidence))

    def luminance(azimuth):
        return render_tile(np.ones((61, 3, 40)), height, (0, 0), pitch_mm=pitch_mm, weights=xyz_weights("D65"),
                           light=light_vector(azimuth, incidence), halo=halo, specular_ratio=0.0)[1]

    toward_step = luminance(0.0)  # lamp on the +x side: the step shades the pixels before it
    assert np.all(toward_step[:, 13:20] == 0.0)
    np.testing.assert_allclose(toward_step[:, :13], lit, rtol=1e-12)
    np.testing.assert_allclose(toward_step[:, 22:], lit, rtol=1e-12)
    away = luminance(180.0)  # lamp on the -x side: the step's foot is lit
    np.testing.assert_allclose(away[:, :19], lit, rtol=1e-12)


# ---- renders of the simulated 263 x 300 px painting (131 px chunks: ragged) ----
SCENE = Scene(exposure=1.0)  # the paper's light, little clipping: the comparisons below see real values


@pytest.fixture(scope="module")
def whole(full_run, tmp_path_factory):
    """The painting rendered in one window, read back by tifffile."""
    path = tmp_path_factory.mktemp("render") / "whole.tif"
    done = render(full_run.archive, path, SCENE, window=(1000, 1000))
    with tifffile.TiffFile(path) as tif:
        image = tif.asarray()
        recorded = json.loads(tif.pages[0].description)
    assert image.shape == (263, 300, 3) and image.dtype == np.uint16
    assert recorded["scene"]["exposure"] == 1.0 and recorded["shadow_halo_px"] == done["halo_px"]
    assert done["halo_px"] > 64  # longer than the tiled render's windows below
    return image


def test_tiled_render_equals_whole(full_run, whole, tmp_path):
    render(full_run.archive, tmp_path / "tiled.tif", SCENE, window=(64, 64))
    tiled = tifffile.imread(tmp_path / "tiled.tif")
    assert np.abs(tiled.astype(np.int64) - whole).max() <= 1
    inside = whole[80:180, 80:220]
    assert (inside == 0).all(axis=-1).mean() > 0.05 and np.percentile(inside, 90) > 10000  # shadows and light


def test_windows_decode_as_xarray_does(full_run):
    plan = plan_render(full_run.archive, Scene(normals="photometric"))
    ds = xr.open_zarr(full_run.archive)
    for name in ("reflectance", "normal"):
        window = np.asarray(plan._read(name, (slice(None), slice(100, 250), slice(30, 170))))
        expected = ds[name][:, 100:250, 30:170].values
        assert window.dtype == np.float32 and np.isnan(expected).any()  # the fill value is decoded too
        np.testing.assert_array_equal(window, expected.astype(np.float32))


def test_region_is_the_crop_and_png_the_tiff_in_8_bits(full_run, whole, tmp_path):
    ds = xr.open_zarr(full_run.archive)
    region = (float(ds.x[50]), float(ds.y[40]), float(ds.x[179]), float(ds.y[150]))
    render(full_run.archive, tmp_path / "part.tif", SCENE, region_mm=region, window=(64, 64))
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "part.tif"), whole[40:151, 50:180])
    render(full_run.archive, tmp_path / "whole.png", SCENE, window=(1000, 1000))
    with Image.open(tmp_path / "whole.png") as png:
        assert png.mode == "RGB" and png.size == (300, 263)
        assert json.loads(png.text["Comment"])["scene"]["incidence_deg"] == 80.0
        eight = np.asarray(png)
    assert np.abs(eight - whole * (255 / 65535)).max() <= 0.5 + 0.5 * 255 / 65535


def test_scale_averages_the_render_in_linear_light(full_run, whole, tmp_path):
    render(full_run.archive, tmp_path / "scaled.tif", SCENE, scale=3)
    scaled = tifffile.imread(tmp_path / "scaled.tif")
    assert scaled.shape == (88, 100, 3)
    linear = colour.models.eotf_sRGB(whole / 65535)
    clipped = ((whole == 0) | (whole == 65535)).any(axis=-1)
    padded = np.pad(linear, ((0, 1), (0, 0), (0, 0)), constant_values=np.nan)  # 263 rows: a partial last block
    blocks = np.nanmean(padded.reshape(88, 3, 100, 3, 3), axis=(1, 3))
    kept = ~np.pad(clipped, ((0, 1), (0, 0)), constant_values=False).reshape(88, 3, 100, 3).any(axis=(1, 3))
    assert kept.mean() > 0.2
    # two roundings to 16 bits (0.5 / 65535 each) through the sRGB EOTF, whose slope is at most 2.28
    np.testing.assert_allclose(colour.models.eotf_sRGB(scaled / 65535)[kept], blocks[kept], atol=3.5e-5)


def test_cli_bad_illuminant_is_one_line_exit_2(full_run, tmp_path):
    out = tmp_path / "never.tif"
    result = subprocess.run(paintscan_command("render", full_run.archive, "-o", out, "--illuminant", "D6S"),
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.startswith("paintscan: error: illuminant 'D6S': neither a CSV file")
    assert result.stderr.count("\n") == 1 and not out.exists()


def test_cli_options_reach_the_scene(full_run, tmp_path):
    ds = xr.open_zarr(full_run.archive)
    region = (float(ds.x[20]), float(ds.y[30]), float(ds.x[140]), float(ds.y[120]))
    subprocess.run(paintscan_command("-q", "render", full_run.archive, "-o", tmp_path / "cli.tif", "--illuminant", "A",
                                     "--azimuth", "30", "--incidence", "70", "--view", "200,20", "--roughness", "0.1",
                                     "--fresnel-index", "1.5", "--specular-ratio", "20", "--normals", "photometric",
                                     "--no-shadows", "--region", ",".join(map(str, region)), "--scale", "2",
                                     "--exposure", "2"), check=True)
    scene = Scene(illuminant="A", azimuth_deg=30, incidence_deg=70, view_azimuth_deg=200, view_incidence_deg=20,
                  roughness=0.1, fresnel_index=1.5, specular_ratio=20, normals="photometric", shadows=False, exposure=2)
    render(full_run.archive, tmp_path / "api.tif", scene, region_mm=region, scale=2)
    expected = tifffile.imread(tmp_path / "api.tif")
    assert expected.shape == (46, 61, 3)
    np.testing.assert_array_equal(tifffile.imread(tmp_path / "cli.tif"), expected)
    render(full_run.archive, tmp_path / "default.tif", Scene(), region_mm=region, scale=2)
    assert not np.array_equal(tifffile.imread(tmp_path / "default.tif"), expected)
