"""Colour of reflectance spectra: CIE XYZ (1931 2 degree) under D65, sRGB previews and CIE DE2000.

Pure NumPy kernels (colour-science for the tabulated constants and for DE2000); the dask layer is
in ``reflectance.rgb_preview``.

The tristimulus values are ``X = k sum_j s_j E_j xbar_j`` with D65 for E, the CIE 1931 2 degree
colour-matching functions on the project's grid (400..700 nm, 5 nm) and ``k`` such that the
perfect diffuser (s = 1) has Y = 1. The white point of CIELAB is that perfect diffuser, so a
reflectance of 1 has L* = 100, a* = b* = 0 exactly, and its sRGB is (1, 1, 1) to within the
small difference between the 400..700 nm D65 white and the sRGB white point (< 0.3 %).

References
----------
IEC 61966-2-1:1999 (sRGB). CIE 15:2018 Colorimetry. Sharma, G., Wu, W., Dalal, E. N. (2005),
"The CIEDE2000 color-difference formula", Color Res. Appl. 30, 21-30, doi:10.1002/col.20070.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from paintscan_dask.model.spectra import colour_matching_functions, illuminant_spd

ILLUMINANT = "D65"
RGB_DTYPE = np.uint8
"""Dtype of the archive's ``rgb`` preview: 8-bit sRGB (gamma-encoded), what every viewer shows."""


@lru_cache(maxsize=None)
def xyz_weights(illuminant: str = ILLUMINANT) -> np.ndarray:
    """Weights (61, 3) with ``XYZ = s @ weights``, normalised so that s = 1 gives Y = 1.

    Examples
    --------
    >>> w = xyz_weights()
    >>> round(float(w[:, 1].sum()), 12)
    1.0
    """
    weights = spectrum_xyz_weights(illuminant_spd(illuminant))
    weights.setflags(write=False)
    return weights


def spectrum_xyz_weights(power) -> np.ndarray:
    """Weights (61, 3) ``E(lambda) xbar(lambda) / sum E ybar`` of a light of relative spectral power ``power``
    (61,), so that ``XYZ = s @ weights`` gives the perfect diffuser (s = 1) Y = 1."""
    weights = np.asarray(power, dtype=np.float64)[:, None] * colour_matching_functions()
    return weights / weights[:, 1].sum()


def white_xyz(illuminant: str = ILLUMINANT) -> np.ndarray:
    """XYZ (3,) of the perfect diffuser under the illuminant (Y = 1): the CIELAB white point."""
    return xyz_weights(illuminant).sum(axis=0)


def spectra_to_xyz(spectra, *, axis: int = -1, illuminant: str = ILLUMINANT) -> np.ndarray:
    """CIE XYZ (Y = 1 for the perfect diffuser) of reflectances along ``axis`` (61 samples).

    The XYZ axis replaces the wavelength axis; NaN spectra give NaN.
    """
    s = np.moveaxis(np.asarray(spectra, dtype=np.float64), axis, -1)
    return np.moveaxis(s @ xyz_weights(illuminant), -1, axis)


def xyz_to_linear_srgb(xyz, *, axis: int = -1) -> np.ndarray:
    """Linear sRGB of XYZ (Y = 1 is white) along ``axis``; no clipping."""
    import colour

    matrix = colour.RGB_COLOURSPACES["sRGB"].matrix_XYZ_to_RGB
    xyz = np.moveaxis(np.asarray(xyz, dtype=np.float64), axis, -1)
    return np.moveaxis(xyz @ matrix.T, -1, axis)


def srgb_encode(linear) -> np.ndarray:
    """sRGB transfer function (IEC 61966-2-1) of linear values, clipped to [0, 1] first."""
    v = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1 / 2.4) - 0.055)


def spectra_to_srgb(spectra, *, axis: int = -1, illuminant: str = ILLUMINANT) -> np.ndarray:
    """Gamma-encoded sRGB in [0, 1] (float64) of reflectances along ``axis``; NaN stays NaN.

    Examples
    --------
    >>> np.round(spectra_to_srgb(np.ones(61)), 2).tolist()
    [1.0, 1.0, 1.0]
    """
    lin = xyz_to_linear_srgb(spectra_to_xyz(spectra, axis=axis, illuminant=illuminant), axis=axis)
    out = srgb_encode(lin)
    return np.where(np.isnan(lin), np.nan, out)


def to_uint8(srgb) -> np.ndarray:
    """8-bit sRGB code values of encoded sRGB in [0, 1]; NaN (uncovered) becomes 0 (black)."""
    v = np.nan_to_num(np.asarray(srgb, dtype=np.float64), nan=0.0)
    return np.rint(np.clip(v, 0.0, 1.0) * 255.0).astype(RGB_DTYPE)


def srgb_preview_kernel(reflectance) -> np.ndarray:
    """Kernel: reflectance tile (61, y, x) -> 8-bit sRGB preview tile (y, x, 3) under D65."""
    srgb = spectra_to_srgb(np.moveaxis(np.asarray(reflectance), 0, -1))
    return to_uint8(srgb)


def xyz_to_lab(xyz, *, illuminant: str = ILLUMINANT) -> np.ndarray:
    """CIELAB (L* in 0..100) of XYZ (..., 3), white = the perfect diffuser under the illuminant."""
    import colour

    # colour's XYZ_to_Lab takes the white's chromaticity and assumes Y_white = 1, as here
    return colour.XYZ_to_Lab(np.asarray(xyz, dtype=np.float64), colour.XYZ_to_xy(white_xyz(illuminant)))


def spectra_to_lab(spectra, *, axis: int = -1, illuminant: str = ILLUMINANT) -> np.ndarray:
    """CIELAB (L* in 0..100) of reflectances along ``axis``, white = perfect diffuser under D65."""
    xyz = np.moveaxis(spectra_to_xyz(spectra, axis=axis, illuminant=illuminant), axis, -1)
    return np.moveaxis(xyz_to_lab(xyz, illuminant=illuminant), -1, axis)


def delta_e2000(spectra_a, spectra_b, *, axis: int = -1, illuminant: str = ILLUMINANT) -> np.ndarray:
    """CIE DE2000 between two sets of reflectances along ``axis`` (colour.delta_E, "CIE 2000").

    The wavelength axis is reduced away; NaN in either gives NaN.

    Examples
    --------
    >>> s = np.linspace(0.2, 0.6, 61)
    >>> float(delta_e2000(s, s))
    0.0
    """
    import colour

    lab_a = np.moveaxis(spectra_to_lab(spectra_a, axis=axis, illuminant=illuminant), axis, -1)
    lab_b = np.moveaxis(spectra_to_lab(spectra_b, axis=axis, illuminant=illuminant), axis, -1)
    return np.asarray(colour.delta_E(lab_a, lab_b, method="CIE 2000"))


def rmse(spectra_a, spectra_b, *, axis: int = -1) -> np.ndarray:
    """Root-mean-square difference over wavelengths (the paper's RMSE) along ``axis``."""
    d = np.asarray(spectra_a, dtype=np.float64) - np.asarray(spectra_b, dtype=np.float64)
    return np.sqrt(np.mean(d**2, axis=axis))
