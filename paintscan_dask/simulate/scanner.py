"""Imaging physics of the six-band flatbed scanner, one tile at a time.

Everything here works in a scan's own (scanner) frame: the lamps are fixed there,
the sensor looks straight down (v = (0, 0, 1)), and heights are sampled on the
scan's pixel grid so that normals and shadows follow the rotated painting.
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.model.conventions import (DEFAULT_INCIDENCE_DEG, FULL_SCALE, UM_PER_MM, WAVELENGTH_STEP_NM,
                                             WAVELENGTHS, light_vector, normals_from_gradients, placement_affine)
from paintscan_dask.model.spectra import camera_sensitivities, illuminant_spd

WHITE_LAMP = "FL11"
"""CIE FL11, a narrow triphosphor fluorescent lamp."""
BLUE_LAMP = "FL3.15"
"""CIE FL3.15 (a daylight fluorescent), seen through the blue filter ``blue_filter``."""

ROUGHNESS_M = 0.06
CS_OVER_CD = 76.9
REFRACTIVE_INDEX = 2.5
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


def cast_shadow(height_um, direction_xy, halo, *, pitch_um, incidence_deg, max_relief_um):
    """Cast shadow of the interior of a haloed height tile, by ray marching toward the lamp.

    A pixel is shadowed if the height field rises above the ray leaving it toward
    the lamp (horizontal direction ``direction_xy`` in pixels, climbing
    ``pitch_um / tan(incidence)`` um per pixel). Samples between pixels are bilinear.

    Returns a bool array of the interior (``halo`` trimmed from every side).
    """
    rise = pitch_um / np.tan(np.deg2rad(incidence_deg))
    steps = int(np.ceil(max_relief_um / rise))
    if steps > halo:
        raise ValueError(f"halo {halo} px is shorter than the shadow reach {steps} px")
    rows, cols = height_um.shape[0] - 2 * halo, height_um.shape[1] - 2 * halo
    base = height_um[halo:halo + rows, halo:halo + cols]
    shadow = np.zeros(base.shape, dtype=bool)
    for k in range(1, steps + 1):
        ox, oy = k * direction_xy[0], k * direction_xy[1]
        ix, iy = int(np.floor(ox)), int(np.floor(oy))
        fx, fy = ox - ix, oy - iy
        ahead = 0.0
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                if wx * wy > 1e-9:
                    r, c = halo + iy + dy, halo + ix + dx
                    ahead = ahead + wx * wy * height_um[r:r + rows, c:c + cols]
        shadow |= ahead > base + k * rise
    return shadow


def cook_torrance_specular(normal, light, *, m=ROUGHNESS_M, ior=REFRACTIVE_INDEX):
    """Specular factor F D G / (n . v) of Cook-Torrance for a sensor looking down.

    Beckmann distribution ``D = exp(-tan^2 a / m^2) / (pi m^2 cos^4 a)``, the
    unpolarised Fresnel term of a dielectric of index ``ior`` and the
    Cook-Torrance masking term G. Zero where the lamp is behind the surface.
    """
    view = np.array([0.0, 0.0, 1.0])
    half = (light + view) / np.linalg.norm(light + view)
    n_dot_h = np.clip(np.tensordot(half, normal, 1), 1e-6, 1.0)
    n_dot_l = np.tensordot(light, normal, 1)
    n_dot_v = np.clip(normal[2], 1e-6, 1.0)
    v_dot_h = float(half @ view)
    cos2 = n_dot_h**2
    d = np.exp(-(1 - cos2) / (cos2 * m**2)) / (np.pi * m**2 * cos2**2)
    g = np.minimum(1.0, np.minimum(2 * n_dot_h * n_dot_v / v_dot_h, 2 * n_dot_h * np.clip(n_dot_l, 0, None) / v_dot_h))
    c = float(half @ light)
    gg = np.sqrt(ior**2 + c**2 - 1)
    f = 0.5 * (gg - c) ** 2 / (gg + c) ** 2 * (1 + (c * (gg + c) - 1) ** 2 / (c * (gg - c) + 1) ** 2)
    return np.where(n_dot_l > 0, f * d * g / n_dot_v, 0.0)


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

