"""`paintscan export`: every file read back by a third-party reader (tifffile, Pillow, OpenCV, plyfile,
Spectral Python) and compared with the archive (263 x 300 px, ragged 131 px chunks) to the file's rounding;
--region and --scale against xarray's own sel / coarsen of the archive."""

from __future__ import annotations

import io
import json
import subprocess
import xml.etree.ElementTree as ElementTree

import cv2
import dask
import dask.array
import numpy as np
import plyfile
import pytest
import spectral.io.envi as envi
import tifffile
from PIL import Image, ImageCms

from paintscan_dask import products
from paintscan_dask.errors import PaintscanError
from paintscan_dask.exports import export, layers
from paintscan_dask.io.archive import open_archive

from conftest import paintscan_command

CODE = 65535
FLOAT32_ULP_AT_1 = 2.0 ** -23


@pytest.fixture(scope="module")
def ds(full_run):
    return open_archive(full_run.archive)


def _pixels_per_cm(page):
    numerator, denominator = page.tags["XResolution"].value
    assert page.tags["YResolution"].value == (numerator, denominator)
    assert page.tags["ResolutionUnit"].value == tifffile.RESUNIT.CENTIMETER
    return numerator / denominator


def _decoded(codes):
    return codes.astype(np.float64) / CODE * 2.0 - 1.0


def _coarsened(data, factor):
    return data.coarsen(y=factor, x=factor, boundary="pad").mean()


@pytest.mark.parametrize("layer", [layers.normal_codes, layers.colour_codes, layers.height_um, layers.reflectance])
def test_the_layers_stay_lazy_so_that_exports_compute_them_piece_by_piece(ds, layer):
    def refuse(*args, **kwargs):
        raise AssertionError("a layer was computed while being built")

    with dask.config.set(scheduler=refuse):
        assert isinstance(layer(ds, scale=2).data, dask.array.Array)


def test_normals_png_holds_the_normals_to_16_bits_with_the_convention_and_black_where_none(ds, tmp_path):
    path = export(ds, "normals", tmp_path / "normals.png")
    normals = ds.normal.transpose("y", "x", "component").values
    codes = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1]  # OpenCV (libpng) reads BGR
    assert codes.dtype == np.uint16 and codes.shape == normals.shape
    known = np.isfinite(normals).all(axis=-1)
    assert 0 < known.sum() < known.size
    assert np.abs(_decoded(codes[known]) - normals[known]).max() <= 1 / CODE + FLOAT32_ULP_AT_1
    assert (codes[~known] == 0).all()
    with Image.open(path) as image:  # Pillow reads 16-bit RGB as its high bytes
        assert image.size == (ds.sizes["x"], ds.sizes["y"])
        assert "(n + 1) / 2 * 65535" in image.info["Description"] and "y down" in image.info["Description"]
        assert json.loads(image.info["Comment"])["pixel_size_mm"] == ds.attrs["pixel_pitch_mm"]
        assert np.array_equal(np.asarray(image), (codes >> 8).astype(np.uint8))
        assert image.info["dpi"][0] == pytest.approx(25.4 / ds.attrs["pixel_pitch_mm"], rel=1e-4)


def test_normals_tiff_y_up_negates_y_and_says_so(ds, tmp_path):
    path = export(ds, "normals", tmp_path / "normals.tif", y_up=True)
    normals = ds.normal.transpose("y", "x", "component").values * np.array([1.0, -1.0, 1.0])
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        codes = page.asarray()
        assert page.photometric == tifffile.PHOTOMETRIC.RGB and page.is_tiled
        assert "y up" in json.loads(page.description)["convention"]
    known = np.isfinite(normals).all(axis=-1)
    assert np.abs(_decoded(codes[known]) - normals[known]).max() <= 1 / CODE + FLOAT32_ULP_AT_1


def test_normals_at_a_scale_are_the_block_means_made_unit(ds, tmp_path):
    path = export(ds, "normals", tmp_path / "normals.tif", scale=3)
    mean = _coarsened(ds.normal, 3)
    unit = (mean / np.sqrt((mean ** 2).sum("component", skipna=False))).transpose("y", "x", "component").values
    codes = tifffile.imread(path)
    assert codes.shape == unit.shape == (88, 100, 3)
    known = np.isfinite(unit).all(axis=-1)
    assert np.abs(_decoded(codes[known]) - unit[known]).max() <= 1 / CODE + 4 * FLOAT32_ULP_AT_1


def test_height_tiff_is_the_height_exactly_with_the_pixel_size_in_its_resolution(ds, tmp_path):
    path = export(ds, "height", tmp_path / "height.tiff")
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        assert page.dtype == np.float32 and page.is_tiled
        assert np.array_equal(page.asarray(), ds.height.values, equal_nan=True)
        assert _pixels_per_cm(page) == pytest.approx(10 / ds.attrs["pixel_pitch_mm"], rel=1e-6)
        assert page.tags[42113].value == "nan"
        assert json.loads(page.description)["units"] == "um"


def test_height_of_a_region_at_a_scale_is_xarrays_sel_and_coarsen(ds, tmp_path):
    region = (1.0, 2.5, 9.0, 7.25)  # mm; x0, y0, x1, y1
    path = export(ds, "height", tmp_path / "height.tif", region_mm=region, scale=4)
    expected = _coarsened(ds.height.sel(x=slice(1.0, 9.0), y=slice(2.5, 7.25)), 4)
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        values = page.asarray()
        assert _pixels_per_cm(page) == pytest.approx(10 / (4 * ds.attrs["pixel_pitch_mm"]), rel=1e-6)
        described = json.loads(page.description)
    assert values.shape == expected.shape and values.shape[0] < ds.sizes["y"] // 4
    assert np.array_equal(values, expected.values.astype(np.float32), equal_nan=True)
    assert described["x0_mm"] == pytest.approx(float(expected.x[0]), abs=1e-6)
    assert described["y0_mm"] == pytest.approx(float(expected.y[0]), abs=1e-6)


def test_colour_tiff_is_16_bit_srgb_with_an_icc_profile_that_lcms_opens(ds, tmp_path):
    path = export(ds, "colour", tmp_path / "colour.tif", illuminant="D50")
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        codes = page.asarray()
        assert page.dtype == np.uint16 and page.photometric == tifffile.PHOTOMETRIC.RGB
        profile = ImageCms.ImageCmsProfile(io.BytesIO(page.tags[34675].value))
        assert json.loads(page.description)["illuminant"] == "D50"
    assert "sRGB" in ImageCms.getProfileDescription(profile)
    expected = products.colour(ds, illuminant="D50").values
    known = np.isfinite(expected).all(axis=-1)
    assert 0 < known.sum() < known.size
    assert np.abs(codes[known] / CODE - expected[known]).max() <= 0.5 / CODE + FLOAT32_ULP_AT_1
    assert (codes[~known] == 0).all()


def test_mesh_ply_has_a_vertex_per_known_height_and_two_upward_triangles_per_known_quad(ds, tmp_path):
    path = export(ds, "mesh", tmp_path / "mesh.ply", scale=2, vertex_colour=True)
    height = _coarsened(ds.height, 2)
    mesh = plyfile.PlyData.read(path)
    assert mesh.header.splitlines()[1] == "format binary_little_endian 1.0"
    vertex, face = mesh["vertex"].data, mesh["face"].data
    known = np.isfinite(height.values)
    rows, cols = np.nonzero(known)
    assert len(vertex) == known.sum()
    assert np.array_equal(vertex["x"], height.x.values[cols].astype(np.float32))
    assert np.array_equal(vertex["y"], -height.y.values[rows].astype(np.float32))
    np.testing.assert_allclose(vertex["z"] * 1000.0, height.values[known], rtol=2 ** -22, atol=1e-3)
    srgb = products.colour(products.area_mean(ds[["reflectance"]], 2)).values[known]
    rgb = np.column_stack([vertex["red"], vertex["green"], vertex["blue"]])
    finite = np.isfinite(srgb).all(axis=-1)
    assert np.abs(rgb[finite] / 255.0 - srgb[finite]).max() <= 0.5 / 255 + FLOAT32_ULP_AT_1

    quads = known[:-1, :-1] & known[:-1, 1:] & known[1:, :-1] & known[1:, 1:]
    corners = np.stack(face["vertex_indices"])
    assert len(corners) == 2 * quads.sum()
    xs, ys = vertex["x"][corners], vertex["y"][corners]
    step_x, step_y = np.diff(height.x.values).max(), np.diff(height.y.values).max()
    assert (np.ptp(xs, axis=1) <= step_x * 1.0001).all() and (np.ptp(ys, axis=1) <= step_y * 1.0001).all()
    quad_of_face = np.column_stack([xs.min(axis=1), ys.max(axis=1)])
    assert (np.unique(quad_of_face, axis=0, return_counts=True)[1] == 2).all()
    p = np.stack([xs, ys, vertex["z"][corners]], axis=-1).astype(np.float64)
    assert (np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])[:, 2] > 0).all()  # counter-clockwise seen from +z


def test_reflectance_tiff_is_the_cube_exactly_with_its_wavelengths(ds, tmp_path):
    path = export(ds, "reflectance", tmp_path / "reflectance.tif")
    expected = ds.reflectance.transpose("y", "x", "wavelength").values.astype(np.float32)
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        assert page.dtype == np.float32 and page.samplesperpixel == 61
        assert np.array_equal(page.asarray(), expected, equal_nan=True)
        assert json.loads(page.description)["wavelength_nm"] == ds.wavelength.values.tolist()
        items = ElementTree.fromstring(page.tags[42112].value).findall("Item[@name='CENTRAL_WAVELENGTH_UM']")
    assert [float(item.text) * 1000 for item in items] == pytest.approx(ds.wavelength.values.tolist())


@pytest.mark.filterwarnings("ignore:Image data contains NaN values")  # Spectral Python's note; NaN is meant
def test_reflectance_envi_of_a_region_is_xarrays_sel_exactly(ds, tmp_path):
    region = (2.0, 1.0, 11.0, 6.5)
    path = export(ds, "reflectance", tmp_path / "cube.img", region_mm=region)
    expected = ds.reflectance.sel(x=slice(2.0, 11.0), y=slice(1.0, 6.5)).transpose("y", "x", "wavelength")
    image = envi.open(str(path))
    assert (image.nrows, image.ncols, image.nbands) == expected.shape
    assert image.metadata["interleave"] == "bsq" and image.metadata["wavelength units"] == "Nanometers"
    assert image.bands.centers == ds.wavelength.values.tolist()
    assert np.array_equal(image.load(), expected.values.astype(np.float32), equal_nan=True)
    assert np.isnan(float(image.metadata["data ignore value"]))


def test_bad_exports_are_refused_in_one_line(ds, full_run, tmp_path):
    with pytest.raises(PaintscanError, match="region"):
        export(ds, "height", tmp_path / "h.tif", region_mm=(100, 100, 120, 130))
    with pytest.raises(PaintscanError, match=r"\.tif or \.tiff"):
        export(ds, "height", tmp_path / "h.png")
    with pytest.raises(PaintscanError, match="y_up"):
        export(ds, "colour", tmp_path / "c.tif", y_up=True)
    with pytest.raises(PaintscanError, match="scale"):
        export(ds, "height", tmp_path / "h.tif", scale=0)
    with pytest.raises(PaintscanError, match="has no normal"):
        export(ds.drop_vars("normal"), "normals", tmp_path / "n.png")
    assert list(tmp_path.iterdir()) == []  # nothing half-written
    result = subprocess.run(paintscan_command("export", full_run.archive, "normal", "-o", tmp_path / "n.png"),
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "'normals'" in result.stderr
