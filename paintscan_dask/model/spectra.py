"""Measured spectral data from colour-science, resampled to the project's grid.

Lamp spectra, camera sensitivities, V(lambda), colour-matching functions and
sets of measured surface reflectances: nothing here is hand-typed.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.errors import PaintscanError


def _shape():
    import colour

    return colour.SpectralShape(WAVELENGTHS[0], WAVELENGTHS[-1], WAVELENGTHS[1] - WAVELENGTHS[0])


def _resample(distribution) -> np.ndarray:
    """Values of a colour (multi) spectral distribution on WAVELENGTHS."""
    resampled = distribution.copy().align(_shape())
    return np.asarray(resampled.values, dtype=np.float64)


def _check_name(kind: str, name: str, names) -> None:
    if name not in names:
        raise PaintscanError(f"unknown {kind} {name!r}; choose one of: {', '.join(sorted(names))}")


@lru_cache(maxsize=None)
def illuminant_spd(name: str) -> np.ndarray:
    """Relative spectral power (61,) of a CIE illuminant or measured light source.

    ``name`` is a key of ``colour.SDS_ILLUMINANTS`` (``"FL11"``, ``"D65"``, ...)
    or of ``colour.SDS_LIGHT_SOURCES``. Scaled to a maximum of 1.
    """
    import colour

    sources = {**colour.SDS_LIGHT_SOURCES, **colour.SDS_ILLUMINANTS}
    _check_name("illuminant", name, sources)
    values = _resample(sources[name])
    return values / values.max()


@lru_cache(maxsize=None)
def camera_sensitivities(name: str = "Nikon 5100 (NPL)") -> np.ndarray:
    """Measured RGB sensitivities (61, 3) of a camera, scaled to a maximum of 1."""
    import colour

    _check_name("camera", name, colour.MSDS_CAMERA_SENSITIVITIES)
    values = _resample(colour.MSDS_CAMERA_SENSITIVITIES[name])
    return values / values.max()


@lru_cache(maxsize=None)
def luminous_efficiency() -> np.ndarray:
    """CIE 1924 photopic luminous efficiency V(lambda), shape (61,)."""
    import colour

    return _resample(colour.SDS_LEFS["CIE 1924 Photopic Standard Observer"])


@lru_cache(maxsize=None)
def colour_matching_functions() -> np.ndarray:
    """CIE 1931 2-degree colour-matching functions (61, 3): x-bar, y-bar, z-bar."""
    import colour

    return _resample(colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"])


def _colourchecker(key):
    import colour

    return list(colour.SDS_COLOURCHECKERS[key].values())


def _cfi2017():
    import colour
    from colour.quality.cfi2017 import load_TCS_CIE2017

    shape = colour.SpectralShape(380, 780, 5)
    return [load_TCS_CIE2017(shape)]


def _nist_cqs():
    from colour.quality.datasets import SDS_VS

    return list(SDS_VS["NIST CQS 9.0"].values())


def _cie_tcs():
    from colour.quality.datasets import SDS_TCS

    return list(SDS_TCS["CIE 1995"].values())


REFLECTANCE_SETS = {
    "colorchecker": lambda: _colourchecker("BabelColor Average"),
    "colorchecker-ohta": lambda: _colourchecker("ColorChecker N Ohta"),
    "cie2017-tcs": _cfi2017,
    "nist-cqs": _nist_cqs,
    "cie1995-tcs": _cie_tcs,
    "pmc": lambda: _colourchecker("PMC"),
}
"""Measured reflectance sets shipped with colour-science, by name.

- ``colorchecker``: the 24 patches of the X-Rite ColorChecker (BabelColor average).
- ``colorchecker-ohta``: the same chart measured by N. Ohta.
- ``cie2017-tcs``: the 99 colour evaluation samples of CIE 224:2017 / TM-30.
- ``nist-cqs``: the 15 samples of the NIST colour quality scale 9.0.
- ``cie1995-tcs``: the 14 test colour samples of CIE 13.3 (CRI).
- ``pmc``: the 30 patches of the preferred memory colour chart (skin tones, foods, foliage, sky,
  unitary hues, a grey scale), measured 400..700 nm in 10 nm steps; Luo, M. R. (2024), Color Res.
  Appl., doi:10.1002/col.22940, as shipped by colour-science (BSD-3-Clause). Not in the default
  prior: 4 of its patches are copies of ColorChecker patches (within the RMSE 0.0133 that parts two
  laboratories' spectra of one patch), so with it the simulator's paints would no longer all be
  unseen. Mixed into the default prior's KM mixtures with those copies left out, it lowered the
  held-out RMSE by 12 % (ColorChecker), 6 % (its KM mixtures) and 6 % (Ohta's ColorChecker), by
  8, 5 and 0 % with its near relatives of them (RMSE 0.025) left out too;
  ``benchmarks/prior_sets.py``, ``docs/accuracy.md`` ("Richer measured priors").
"""


@lru_cache(maxsize=None)
def reflectance_set(name: str) -> np.ndarray:
    """Measured reflectances (n, 61) of a named set (see ``REFLECTANCE_SETS``)."""
    _check_name("reflectance set", name, REFLECTANCE_SETS)
    rows = [_resample(sd) for sd in REFLECTANCE_SETS[name]()]
    # a multi-spectral distribution resamples to (61, n), a single one to (61,)
    values = np.vstack([np.atleast_2d(r.T) if r.ndim == 2 else r[None] for r in rows])
    return np.clip(values, 0.0, 1.0)
