"""Imaging physics of the six-band flatbed scanner, one tile at a time.

Everything here works in a scan's own (scanner) frame: the lamps are fixed there,
the sensor looks straight down (v = (0, 0, 1)), and heights are sampled on the
scan's pixel grid so that normals and shadows follow the rotated painting.
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.kernels.cast_shadow import cast_shadow
from paintscan_dask.kernels.cook_torrance import CS_OVER_CD, cook_torrance_specular
from paintscan_dask.model.conventions import (DEFAULT_INCIDENCE_DEG, FULL_SCALE, UM_PER_MM, WAVELENGTH_STEP_NM,
                                             WAVELENGTHS, light_vector, normals_from_gradients, placement_affine)
from paintscan_dask.model.spectra import camera_sensitivities, illuminant_spd

WHITE_LAMP = "FL11"
"""CIE FL11, a narrow triphosphor fluorescent lamp."""
BLUE_LAMP = "FL3.15"
"""CIE FL3.15 (a daylight fluorescent), seen through the blue filter ``blue_filter``."""

HIGHLIGHT_FRACTION = 0.05
"""A pixel is a highlight where the specular signal exceeds this fraction of the diffuse one."""

WHITE_DN = 50000.0
WHITE_REFLECTANCE = 0.9
FULL_WELL_E = 40000.0
READ_NOISE_DN = 3.0


def blue_filter(wavelengths=WAVELENGTHS):
    """Smooth transmission rising toward short wavelengths (0.12 at 700 nm, ~1 at 400 nm)."""
    return 0.12 + 0.88 / (1.0 + np.exp((wavelengths - 500.0) / 30.0))


def lamp_spectra():
    """Relative spectral power (2, 61) of the white and the blue lamp."""
    return np.stack([illuminant_spd(WHITE_LAMP), illuminant_spd(BLUE_LAMP) * blue_filter()])


def spectral_responses():
    """H_i(lambda) (6, 61) = lamp x camera sensitivity, band order white R,G,B, blue R,G,B.

    The matrix H of Eq. 5 is this times the 5 nm step.
    """
    sens = camera_sensitivities()
    return np.concatenate([lamp[:, None] * sens for lamp in lamp_spectra()], axis=1).T


def placement_poses(rng, directions_deg, *, shape, pitch_mm, placement_deg, placement_mm, margin_px):
    """True poses (canvas pixel -> scan pixel) of each direction, with random placement errors.

    The rotation error is uniform in +-placement_deg; the translation uniform in
    +-placement_mm, limited to ``margin_px`` so that the painting stays on the bed.

    Returns
    -------
    theta_deg : ndarray (D,)
    poses : ndarray (D, 2, 3)
    """
    centre = (np.array([shape[1], shape[0]], dtype=np.float64) - 1) / 2.0  # (c, r) of the bed's centre
    shift = min(placement_mm / pitch_mm, margin_px)
    theta = np.asarray(directions_deg, float) + rng.uniform(-placement_deg, placement_deg, len(directions_deg))
    shifts = rng.uniform(-shift, shift, (len(directions_deg), 2))
    return theta, np.stack([placement_affine(t, s, centre) for t, s in zip(theta, shifts)])


class Lamp:
    """A lamp fixed in the scanner, with its fall-off over the bed.

    The profile is ``(1 - a u^2)(1 + b v)`` with u, v in [-1, 1] along the bed's x
    and y: dimmer toward the tube ends along x, a slight drift along y.
    """

    def __init__(self, name, azimuth_deg, *, shape, falloff_x, drift_y, incidence_deg=DEFAULT_INCIDENCE_DEG):
        self.name = name
        self.azimuth_deg = float(azimuth_deg)
        self.incidence_deg = float(incidence_deg)
        self.vector = light_vector(azimuth_deg, incidence_deg)
        self.shape = tuple(shape)
        self.falloff_x, self.drift_y = falloff_x, drift_y

    def profile(self, r0, r1, c0, c1):
        """Relative irradiance on scan rows r0:r1, columns c0:c1 (max over the bed = 1)."""
        half_r, half_c = ((n - 1) / 2.0 for n in self.shape)
        u = (np.arange(c0, c1) - half_c) / half_c
        v = (np.arange(r0, r1) - half_r) / half_r
        return ((1 - self.falloff_x * u**2)[None, :] * (1 + self.drift_y * v)[:, None]
                / (1 + abs(self.drift_y)))


class Scanner:
    """Six-band flatbed scanner: two lamps, an RGB sensor, exposure and noise.

    Parameters
    ----------
    lamps : list of Lamp
        In band order (white first).
    palette : ndarray (P, 61)
        Paint reflectances; the diffuse signal of paint p in band b is ``(H s_p)_b``.
    pitch_mm : float
        Pixel pitch.
    """

    def __init__(self, lamps, palette, *, pitch_mm):
        self.lamps = lamps
        self.pitch_um = pitch_mm * UM_PER_MM
        self.h = spectral_responses() * WAVELENGTH_STEP_NM
        self.hs = palette @ self.h.T  # (P, 6)
        self.h_flat = self.h.sum(axis=1)  # H applied to a unit reflectance
        # per-band gain: the white paper reads WHITE_DN at the brightest point of its lamp
        self.gain = WHITE_DN / (WHITE_REFLECTANCE * self.h_flat)

    def bands(self, k):
        """Band indices of lamp k."""
        return slice(3 * k, 3 * k + 3)

    def geometry(self, height_um, halo, max_relief_um):
        """Normals and, per distinct lamp azimuth, shading terms of a haloed height tile.

        Returns
        -------
        normal : ndarray (3, rows, cols)
            Unit normals of the interior (scanner frame), central differences.
        lit : dict azimuth -> (shade, specular, shadow)
            ``shade = max(n.l, 0) / cos(i)`` outside cast shadows, the Cook-Torrance
            specular factor (``/ cos(i)``, also zero in cast shadow), and the
            shadow mask (cast or attached).
        """
        inner = height_um[halo - 1:height_um.shape[0] - halo + 1, halo - 1:height_um.shape[1] - halo + 1]
        dz_dx = (inner[1:-1, 2:] - inner[1:-1, :-2]) / (2 * self.pitch_um)
        dz_dy = (inner[2:, 1:-1] - inner[:-2, 1:-1]) / (2 * self.pitch_um)
        normal = normals_from_gradients(dz_dx, dz_dy)
        lit = {}
        for lamp in self.lamps:
            if lamp.azimuth_deg in lit:
                continue
            cos_i = lamp.vector[2]
            direction = lamp.vector[:2] / np.linalg.norm(lamp.vector[:2])
            cast = cast_shadow(height_um, direction, halo, pitch_um=self.pitch_um,
                               incidence_deg=lamp.incidence_deg, max_relief_um=max_relief_um)
            n_dot_l = np.tensordot(lamp.vector, normal, 1)
            shade = np.where(cast, 0.0, np.clip(n_dot_l, 0, None) / cos_i)
            spec = np.where(cast, 0.0, CS_OVER_CD * cook_torrance_specular(normal, lamp.vector) / cos_i)
            lit[lamp.azimuth_deg] = (shade, spec, cast | (n_dot_l <= 0))
        return normal, lit

    def signal(self, k, hs, shade, spec, profile):
        """Noise-free counts (rows, cols, 3) of lamp k: diffuse ``H s * shade`` + flat specular."""
        b = self.bands(k)
        diffuse = hs[..., b] * shade[..., None]
        specular = self.h_flat[b] * spec[..., None]
        return (diffuse + specular) * (self.gain[b] * profile[..., None]), specular > HIGHLIGHT_FRACTION * diffuse

    def white(self, k, profile):
        """Noise-free counts (rows, cols, 3) of the matte white paper under lamp k."""
        b = self.bands(k)
        return (WHITE_REFLECTANCE * self.h_flat[b] * self.gain[b]) * profile[..., None]

    @staticmethod
    def expose(counts, rng):
        """Shot noise (full well FULL_WELL_E at full scale), read noise, 16-bit quantisation and clipping."""
        dn_per_e = FULL_SCALE / FULL_WELL_E
        sigma = np.sqrt(np.clip(counts, 0, None) * dn_per_e + READ_NOISE_DN**2)
        noisy = counts + sigma * rng.standard_normal(counts.shape, dtype=np.float32)
        return np.clip(np.rint(noisy), 0, FULL_SCALE).astype(np.uint16)

