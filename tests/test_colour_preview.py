"""Colour of spectra: XYZ under D65, sRGB preview, CIELAB and DE2000 against known answers."""

from __future__ import annotations

import colour
import numpy as np
import pytest

from paintscan_dask.model import colour as cp
from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.model.spectra import reflectance_set


def test_white_reflectance_is_srgb_white():
    srgb = cp.spectra_to_srgb(np.ones(WAVELENGTHS.size))
    np.testing.assert_allclose(srgb, 1.0, atol=0.003)
    assert cp.to_uint8(srgb).tolist() == [255, 255, 255]


def test_grey_has_its_luminance_factor_and_neutral_lab():
    xyz = cp.spectra_to_xyz(np.full(WAVELENGTHS.size, 0.18))
    assert xyz[1] == pytest.approx(0.18)
    lab = cp.spectra_to_lab(np.full(WAVELENGTHS.size, 0.18))
    assert lab[0] == pytest.approx(116 * 0.18 ** (1 / 3) - 16)  # L* on the 0..100 scale
    np.testing.assert_allclose(lab[1:], 0.0, atol=1e-9)
    np.testing.assert_allclose(cp.spectra_to_lab(np.ones(WAVELENGTHS.size)), [100, 0, 0], atol=1e-9)


@pytest.mark.filterwarnings("ignore::colour.utilities.ColourRuntimeWarning")
def test_xyz_agrees_with_colour_science_integration():
    """Our 5 nm, 400..700 nm sums against colour.sd_to_XYZ over 360..780 nm: a few tenths of a DE."""
    patches = reflectance_set("colorchecker")[:6]
    lab_ours = cp.spectra_to_lab(patches)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    d65 = colour.SDS_ILLUMINANTS["D65"]
    white = colour.sd_to_XYZ(colour.sd_ones(), cmfs, d65) / 100
    for lab, values in zip(lab_ours, patches):
        sd = colour.SpectralDistribution(dict(zip(WAVELENGTHS, values)))
        xyz = colour.sd_to_XYZ(sd, cmfs, d65) / 100
        theirs = colour.XYZ_to_Lab(xyz, colour.XYZ_to_xy(white))
        assert colour.delta_E(lab, theirs, method="CIE 2000") < 1.0


def test_de2000_of_identical_spectra_is_zero_and_positive_otherwise():
    s = reflectance_set("colorchecker")
    np.testing.assert_array_equal(cp.delta_e2000(s, s), 0.0)
    de = cp.delta_e2000(s, np.clip(s * 1.05, 0, 1))
    assert de.shape == (len(s),) and np.all(de > 0.1) and np.all(de < 5)


def test_de2000_along_another_axis():
    s = reflectance_set("colorchecker")[:4]
    t = np.clip(s + 0.02, 0, 1)
    np.testing.assert_allclose(cp.delta_e2000(s.T, t.T, axis=0), cp.delta_e2000(s, t))


def test_nan_spectra_give_nan_colour_and_black_preview():
    tile = np.full((WAVELENGTHS.size, 2, 3), 0.5)
    tile[:, 1, 2] = np.nan
    srgb = cp.spectra_to_srgb(np.moveaxis(tile, 0, -1))
    assert np.all(np.isnan(srgb[1, 2])) and np.all(np.isfinite(srgb[0]))
    preview = cp.srgb_preview_kernel(tile)
    assert preview.dtype == np.uint8 and preview.shape == (2, 3, 3)
    assert preview[1, 2].tolist() == [0, 0, 0]
    assert np.all(preview[0] == preview[0, 0])


def test_out_of_gamut_values_are_clipped():
    assert cp.to_uint8(cp.spectra_to_srgb(np.full(WAVELENGTHS.size, 2.0))).tolist() == [255, 255, 255]
    assert cp.to_uint8(cp.spectra_to_srgb(np.full(WAVELENGTHS.size, -0.1))).tolist() == [0, 0, 0]
