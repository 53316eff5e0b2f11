"""The simulated scan set: its layout, and the physics it claims, checked against its own truth."""

import csv

import cv2
import numpy as np
import pytest
import tifffile
import xarray as xr
import yaml

from paintscan_dask.model.conventions import WAVELENGTH_STEP_NM, affine_rotation_deg, light_vector, normals_from_height
from paintscan_dask.errors import PaintscanError
from paintscan_dask.simulate import simulate_scanset

N = 256
DIRECTIONS = [0, 45, 90, 135, 180, 225, 270, 315]


@pytest.fixture(scope="module")
def same(tmp_path_factory):
    calls = []
    out = simulate_scanset(tmp_path_factory.mktemp("same"), size=N, seed=11, tile=128,
                           progress=lambda done, total: calls.append((done, total)))
    return out, calls


@pytest.fixture(scope="module")
def opposite(tmp_path_factory):
    return simulate_scanset(tmp_path_factory.mktemp("opposite"), size=N, seed=12, geometry="opposite", tile=128)


def read_csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def truth(out):
    return xr.open_zarr(out / "truth.zarr")


def lamp_h(out, lamp):
    """The three rows (3, 61) of H (Eq. 5) of one lamp, from the truth."""
    return truth(out).responses.sel(band=[f"{lamp}_{c}" for c in "RGB"]).values * WAVELENGTH_STEP_NM


def normalised(out, direction, lamp):
    """White-normalised scan (rows, cols, 3) in units of H s, and the raw scan."""
    raw = tifffile.imread(out / f"scans/d{direction:03d}_{lamp}.tif").astype(float)
    white = tifffile.imread(out / f"white/{lamp}.tif").astype(float)
    return raw / white * (0.9 * lamp_h(out, lamp).sum(axis=1)), raw


def lambertian(out, lamp, azimuth=0.0):
    """Predicted H s * max(n.l, 0) / cos(i) on the reference grid, and H s alone."""
    ds = truth(out)
    hs = ds.paint_reflectance.values.astype(float) @ lamp_h(out, lamp).T
    hs_map = hs[ds.paint.values]
    light = light_vector(azimuth, 45.0)
    shade = np.clip(np.tensordot(light, ds.normal.values.astype(float), 1), 0, None) / light[2]
    return hs_map * shade[..., None], hs_map


def test_layout_and_tiff_properties(same):
    out, _ = same
    doc = yaml.safe_load((out / "scanset.yaml").read_text())
    assert doc["directions_deg"] == DIRECTIONS and doc["reference_direction"] == 0
    assert list(doc["lamps"]) == ["white", "blue"]
    assert doc["dpi"] == 600.0 and doc["white_reflectance"] == 0.9 and doc["truth"] == "truth.zarr"
    assert "reflectance_prior" not in doc
    paths = [out / doc["scans"].format(direction=d, lamp=lamp) for d in DIRECTIONS for lamp in doc["lamps"]]
    paths += [out / doc["white"].format(lamp=lamp) for lamp in doc["lamps"]]
    for path in paths:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            assert page.shape == (N, N, 3) and page.dtype == np.uint16
            assert page.is_tiled and (page.tilelength, page.tilewidth) == (128, 128)
            assert page.compression == 1 and page.photometric == 2
            assert page.tags["XResolution"].value == (600, 1) and page.tags["ResolutionUnit"].value == 2
    header, responses = read_csv(out / doc["responses"])
    assert header == ["wavelength_nm", "white_R", "white_G", "white_B", "blue_R", "blue_G", "blue_B"]
    assert responses.shape == (61, 7) and responses[0, 0] == 400 and responses[-1, 0] == 700
    header, laser = read_csv(out / doc["laser_heights"])
    assert header == ["x_mm", "y_mm", "height_um"] and laser.shape == (21, 3)
    header, spectro = read_csv(out / doc["spectro_points"])
    assert header[:3] == ["x_mm", "y_mm", "400"] and header[-1] == "700" and spectro.shape == (20, 63)


def test_blue_lamp_is_bluer(same):
    out, _ = same
    _, responses = read_csv(out / "calibration/responses.csv")
    white, blue = responses[:, 1:4].sum(axis=1), responses[:, 4:7].sum(axis=1)
    short, long = responses[:, 0] < 480, responses[:, 0] > 600
    assert blue[short].sum() / blue[long].sum() > 2 * white[short].sum() / white[long].sum()


def test_truth_store(same):
    out, calls = same
    ds = truth(out)
    assert ds.attrs["complete"] is True
    for name, var in ds.variables.items():
        assert "long_name" in var.attrs, name
    for name in ds.data_vars:
        assert "units" in ds[name].attrs, name
    assert ds.height.dims == ("y", "x") and ds.height.dtype == np.float32
    assert ds.normal.dims == ("component", "y", "x") and list(ds.component.values) == ["x", "y", "z"]
    assert ds.shadow.dims == ("direction", "lamp", "row", "col") and ds.shadow.dtype == bool
    pitch = 25.4 / 600
    np.testing.assert_allclose(ds.x.values[:3], [0, pitch, 2 * pitch])
    # truth affine of the reference is the identity; rotations are near the nominal ones
    np.testing.assert_allclose(ds.affine.values[0], [[1, 0, 0], [0, 1, 0]], atol=1e-9)
    assert np.all(np.abs(ds.rotation_deg.values - DIRECTIONS) <= 6.0)
    for affine, rotation in zip(ds.affine.values, ds.rotation_deg.values):
        assert abs((affine_rotation_deg(affine) - rotation + 180) % 360 - 180) < 1e-9
    assert np.any(np.abs(ds.rotation_deg.values[1:] - DIRECTIONS[1:]) > 0.1)
    # progress: monotonic, ends complete
    assert calls[-1][0] == calls[-1][1] and all(a[0] <= b[0] for a, b in zip(calls, calls[1:]))


def test_relief_is_several_hundred_um(same):
    out, _ = same
    ds = truth(out)
    h = ds.height.values[ds.paint.values > 0]
    assert 250 < np.ptp(h) < 1000


def test_truth_normals_match_height(same):
    out, _ = same
    ds = truth(out)
    expected = normals_from_height(ds.height.values, float(ds.attrs["pixel_pitch_mm"]))
    np.testing.assert_allclose(ds.normal.values, expected, atol=1e-4)
    assert np.percentile(np.degrees(np.arccos(ds.normal.values[2])), 90) > 5  # not flat


def unspoiled_z_scores(out, lamp, azimuth=0.0):
    """(observed / Lambertian - 1) / its noise, at lit painting pixels of the reference scan
    that the truth marks neither shadow, highlight nor saturated."""
    ds = truth(out)
    k = ["white", "blue"].index(lamp)
    rho, raw = normalised(out, 0, lamp)
    predicted, _ = lambertian(out, lamp, azimuth)
    white = tifffile.imread(out / f"white/{lamp}.tif").astype(float)
    keep = ~(ds.shadow[0, k] | ds.highlight[0, k] | ds.saturated[0, k]).values & (ds.paint.values > 0)
    keep &= predicted.min(axis=-1) > 0
    rel = rho[keep] / predicted[keep] - 1
    expected = predicted[keep] * white[keep] / (0.9 * lamp_h(out, lamp).sum(axis=1))  # counts if noiseless
    sigma = np.sqrt(1.64 / expected + 1.64 / white[keep] + 9 / expected**2)  # shot (40000 e- full scale) + read
    return rel / sigma, keep


@pytest.mark.parametrize("lamp", ["white", "blue"])
def test_white_normalised_scan_is_lambertian(same, lamp):
    out, _ = same
    z, keep = unspoiled_z_scores(out, lamp)
    assert keep.sum() > 0.2 * N * N
    assert abs(np.median(z)) < 0.1
    assert 0.8 < np.std(z) < 1.25
    assert np.mean(np.abs(z) < 5) > 0.999


def test_shadows_are_dark_and_highlights_bright(same):
    out, _ = same
    ds = truth(out)
    predicted, hs = lambertian(out, "white")
    rho, raw = normalised(out, 0, "white")
    shadow, highlight = ds.shadow[0, 0].values, ds.highlight[0, 0].values
    cast = shadow & (predicted.mean(axis=-1) > 0.3 * hs.mean(axis=-1))  # lit by n.l: the shadow is cast
    assert 0.005 < shadow.mean() < 0.2 and cast.sum() > 50
    assert np.median(rho.sum(-1)[cast] / predicted.sum(-1)[cast]) < 0.1
    assert 0.0005 < highlight.mean() < 0.1
    bright = rho.sum(-1)[highlight] > 1.05 * predicted.sum(-1)[highlight]
    assert bright.mean() > 0.95
    assert (raw[highlight] == 65535).any(axis=-1).mean() > 0.2  # the brightest saturate
    np.testing.assert_array_equal(ds.saturated[0, 0].values, (raw == 65535).any(axis=-1))


def test_opposite_lamps_cast_opposite_shadows(opposite):
    ds = truth(opposite)
    white, blue = ds.shadow[0, 0].values, ds.shadow[0, 1].values
    assert white.mean() > 0.005 and blue.mean() > 0.005
    assert (white & blue).sum() < 0.5 * min(white.sum(), blue.sum())
    z, _ = unspoiled_z_scores(opposite, "blue", azimuth=180.0)  # lit from the other side
    assert abs(np.median(z)) < 0.1 and 0.8 < np.std(z) < 1.25


def test_painting_stays_inside_every_scan(same):
    out, _ = same
    for d in DIRECTIONS:
        rho, _ = normalised(out, d, "white")
        ring = np.concatenate([rho[:3].reshape(-1, 3), rho[-3:].reshape(-1, 3),
                               rho[:, :3].reshape(-1, 3), rho[:, -3:].reshape(-1, 3)])
        _, hs = lambertian(out, "white")
        np.testing.assert_allclose(np.median(ring, axis=0), hs[0, 0], rtol=0.02)  # the grey lid
        assert np.percentile(np.abs(ring / hs[0, 0] - 1), 99) < 0.05


def chromaticity(out, direction):
    """Red chromaticity of the white-lamp scan: Lambertian shading cancels, the paint remains."""
    rho, _ = normalised(out, direction, "white")
    return (rho[..., 0] / np.maximum(rho.sum(axis=-1), 1e-9)).astype(np.float32)


@pytest.mark.parametrize("direction", [45, 180, 315])
def test_true_affine_registers_scans(same, direction):
    out, _ = same
    ds = truth(out)
    j = DIRECTIONS.index(direction)
    ref, scan = chromaticity(out, 0), chromaticity(out, direction)

    def warped(affine, image=scan):
        return cv2.warpAffine(image, affine, (N, N), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)

    window = cv2.createHanningWindow((N, N), cv2.CV_32F)
    true = ds.affine.values[j]
    (dx, dy), _ = cv2.phaseCorrelate(ref, warped(true), window)
    assert np.hypot(dx, dy) < 1.0
    # the nominal pose alone (no placement error) registers worse; shadows and highlights left out
    centre = ((N - 1) / 2, (N - 1) / 2)
    nominal = cv2.getRotationMatrix2D(centre, -direction, 1.0)
    spoiled = (ds.shadow | ds.highlight).sel(lamp="white").values.astype(np.float32)
    keep = (spoiled[0] == 0) & (warped(true, spoiled[j]) == 0)
    keep[:N // 4] = keep[3 * N // 4:] = keep[:, :N // 4] = keep[:, 3 * N // 4:] = False

    def corr(a):
        return np.corrcoef(ref[keep], warped(a)[keep])[0, 1]

    assert corr(true) > 0.9 and corr(true) > corr(nominal) + 0.1


def test_laser_heights_are_truth(same):
    out, _ = same
    ds = truth(out)
    _, laser = read_csv(out / "measurements/laser.csv")
    pitch = float(ds.attrs["pixel_pitch_mm"])
    height = ds.height.values.astype(float)
    for x, y, z in laser:
        c, r = x / pitch, y / pitch
        c0, r0 = int(c), int(r)
        fc, fr = c - c0, r - r0
        expected = (height[r0, c0] * (1 - fc) * (1 - fr) + height[r0, c0 + 1] * fc * (1 - fr)
                    + height[r0 + 1, c0] * (1 - fc) * fr + height[r0 + 1, c0 + 1] * fc * fr)
        assert abs(z - expected) < 1.2
        assert ds.paint.values[r0, c0] > 0  # on the painting


def test_spectro_points_are_uniform_paints(same):
    out, _ = same
    ds = truth(out)
    _, spectro = read_csv(out / "measurements/spectro.csv")
    pitch = float(ds.attrs["pixel_pitch_mm"])
    paints = ds.paint_reflectance.values
    for row in spectro:
        c, r = int(round(row[0] / pitch)), int(round(row[1] / pitch))
        p = ds.paint.values[r, c]
        assert p > 0
        assert np.all(ds.paint.values[r - 1:r + 2, c - 1:c + 2] == p)
        rmse = np.sqrt(np.mean((paints - row[2:]) ** 2, axis=1))
        assert np.argmin(rmse) == p and rmse[p] < 0.006
    assert len(set(np.argmin(((paints[:, None] - spectro[None, :, 2:]) ** 2).sum(-1), axis=0))) >= 5


def test_white_paper_and_falloff(same):
    out, _ = same
    white = tifffile.imread(out / "white/white.tif").astype(float)
    assert abs(white.max(axis=(0, 1)).mean() - 50000) < 1500
    centre, edge = white[:, N // 2 - 5:N // 2 + 5].mean(), white[:, :10].mean()
    assert 0.75 < edge / centre < 0.9


@pytest.fixture(scope="module")
def tiled(tmp_path_factory):
    """144 = 2 * 64 + 16: the last row and column of tiles are partial."""
    return simulate_scanset(tmp_path_factory.mktemp("tiled"), size=144, seed=5, tile=64)


def test_deterministic_per_seed(tiled, tmp_path):
    a = tiled
    b = simulate_scanset(tmp_path / "b", size=144, seed=5, tile=64)
    c = simulate_scanset(tmp_path / "c", size=144, seed=6, tile=64)
    for name in ["scans/d045_blue.tif", "white/white.tif", "measurements/laser.csv"]:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert not np.array_equal(tifffile.imread(a / "scans/d045_blue.tif"), tifffile.imread(c / "scans/d045_blue.tif"))
    np.testing.assert_array_equal(truth(a).height.values, truth(b).height.values)
    assert tifffile.imread(a / "scans/d045_blue.tif").shape == (144, 144, 3)
    assert not np.isnan(truth(a).height.values).any()  # every chunk written


def test_truth_does_not_depend_on_tiling(tiled, tmp_path):
    # one tile against 3 x 3 tiles: the halo carries normals and shadows across tile borders
    whole = truth(simulate_scanset(tmp_path / "whole", size=144, seed=5, tile=144))
    for name in ["height", "normal", "paint", "shadow", "highlight"]:
        np.testing.assert_array_equal(whole[name].values, truth(tiled)[name].values, err_msg=name)


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(PaintscanError, match="same.*opposite"):
        simulate_scanset(tmp_path, size=256, seed=1, geometry="bogus")
    with pytest.raises(PaintscanError, match="128"):
        simulate_scanset(tmp_path, size=64, seed=1)
    with pytest.raises(PaintscanError, match="colorchecker"):
        simulate_scanset(tmp_path, size=128, seed=1, paints="no-such-set")
