"""The scanner as a linear instrument: response matrix, luminance weights, light vectors.

References
----------
Tominaga, S. et al., "Estimation of surface properties for art paintings using
a six-band scanner" (the seed paper), Eq. 2-10.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from paintscan_dask.model.conventions import WAVELENGTH_STEP_NM, WAVELENGTHS, painting_light_vector
from paintscan_dask.model.spectra import luminous_efficiency


def response_matrix(responses) -> np.ndarray:
    """H (bands x 61) with ``h_ij = H_i(lambda_j) * d_lambda`` (Eq. 5).

    Parameters
    ----------
    responses : (bands, 61) array_like
        Spectral responses H_i(lambda) = E_k(lambda) C_c(lambda) on
        ``conventions.WAVELENGTHS``, band order lamp-major.
    """
    responses = np.asarray(responses, dtype=np.float64)
    if responses.ndim != 2 or responses.shape[1] != WAVELENGTHS.size:
        raise ValueError(f"responses must be (bands, {WAVELENGTHS.size}), got {responses.shape}")
    return responses * WAVELENGTH_STEP_NM


def responses_from_parts(lamp_spds, sensitivities) -> np.ndarray:
    """Band responses (lamps*3, 61) from lamp spectra (lamps, 61) x sensor sensitivities (61, 3)."""
    lamp_spds = np.atleast_2d(np.asarray(lamp_spds, dtype=np.float64))
    sensitivities = np.asarray(sensitivities, dtype=np.float64)
    return (lamp_spds[:, None, :] * sensitivities.T[None, :, :]).reshape(-1, WAVELENGTHS.size)


@dataclass(frozen=True)
class LuminanceFit:
    """Least-squares fit of V(lambda) by the band responses (Eq. 7)."""

    weights: np.ndarray  # c_i, (bands,)
    relative_residual: float  # ||V - c H|| / ||V||

    def luminance(self, rho, *, axis: int = 0, scale: float = 1.0):
        """Eq. 8: ``I = w sum_i c_i rho_i`` along ``axis`` of ``rho``."""
        rho = np.moveaxis(np.asarray(rho), axis, -1)
        return scale * (rho @ self.weights)


def fit_luminance(H) -> LuminanceFit:
    """Fit V(lambda) ~ sum_i c_i H_i(lambda) by least squares (Eq. 7).

    ``H`` is the response matrix of ``response_matrix``. The fit is against
    the response functions H_i(lambda) = h_ij / d_lambda, as in Eq. 7, so
    ``luminance(H @ s)`` approximates ``sum_j V(lambda_j) s_j d_lambda``.
    """
    responses = np.asarray(H, dtype=np.float64) / WAVELENGTH_STEP_NM
    v = luminous_efficiency()
    c, *_ = np.linalg.lstsq(responses.T, v, rcond=None)
    residual = np.linalg.norm(v - c @ responses) / np.linalg.norm(v)
    return LuminanceFit(weights=c, relative_residual=float(residual))


def white_signal(H, white_reflectance) -> np.ndarray:
    """``H s_white`` (bands,): what the white paper's bands read in the units of H s."""
    return np.asarray(H) @ np.asarray(white_reflectance, dtype=np.float64)


def light_vectors(lamps, rotations_deg) -> np.ndarray:
    """Unit light vectors (directions, lamps, 3) in the painting frame.

    Parameters
    ----------
    lamps : sequence of scanset.Lamp
        Each with ``azimuth_deg`` (in the scanner) and ``incidence_deg``.
    rotations_deg : (directions,) array_like
        Rotation of the painting in each scan: the registered one, or the
        nominal one before registration.
    """
    rotations = np.asarray(rotations_deg, dtype=np.float64)[:, None]
    azimuths = np.array([lamp.azimuth_deg for lamp in lamps])[None, :]
    incidences = np.array([lamp.incidence_deg for lamp in lamps])[None, :]
    return painting_light_vector(azimuths, incidences, rotations)
