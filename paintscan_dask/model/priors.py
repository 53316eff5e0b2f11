"""Reflectance priors: the statistics of Eq. 6 (``C = E[s s^T]``) from a set of measured spectra.

The paper builds ``C_ss`` from "a database of measured surface spectral reflectances of many
sample surfaces applied with different paints". paintscan's built-in default uses only measured
sets shipped with colour-science, and on purpose **not** the ColorChecker (``'colorchecker'``,
``'colorchecker-ohta'``) that the simulator paints with, nor the rawtoaces training set (it holds
near-copies of ColorChecker patches), so that an evaluation on a simulated painting is an
evaluation on paints the prior has never seen:

- ``cie2017-tcs``: 99 samples of CIE 224:2017 (natural objects, paints, textiles, skin, ...);
- ``nist-cqs``: 15 saturated Munsell samples of the NIST colour quality scale 9.0;
- ``cie1995-tcs``: 14 Munsell samples of CIE 13.3.

plus Kubelka-Munk mixtures of pairs of them (``km_mixtures``): a painting's colours are mostly
mixtures of a few pigments, and mixing in K/S space gives the non-linear shapes (deeper bands,
shifted edges) that a linear span of the measured set alone lacks.

A scan set may bring its own prior (``reflectance_prior:`` CSV, samples as columns):
``Prior(scanset.prior, name=...)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from itertools import combinations

import numpy as np

from paintscan_dask.model.conventions import WAVELENGTHS
from paintscan_dask.errors import PaintscanError
from paintscan_dask.model.spectra import REFLECTANCE_SETS, reflectance_set

DEFAULT_PRIOR_SETS = ("cie2017-tcs", "nist-cqs", "cie1995-tcs")
"""Measured sets of the built-in prior (none of them is the simulator's 'colorchecker')."""

DEFAULT_KM_CONCENTRATIONS = (0.5,)
"""Concentrations of the first paint in the default prior's Kubelka-Munk mixtures."""

KM_CLIP = (0.005, 0.995)


def km_mix(r_a, r_b, c):
    """Kubelka-Munk mixture of two opaque paints with concentration ``c`` of ``r_a``.

    ``K/S = (1 - R)^2 / (2 R)`` mixes linearly in concentration and
    ``R = 1 + K/S - sqrt((K/S)^2 + 2 K/S)`` (single-constant KM, opaque layers).

    Parameters
    ----------
    r_a, r_b : array_like (..., 61)
        Reflectance factors in [0, 1].
    c : float or array_like broadcasting against them
        Concentration of ``r_a`` in [0, 1].

    Examples
    --------
    >>> float(km_mix(0.5, 0.5, 0.3).round(6))
    0.5
    """
    def k_over_s(r):
        r = np.clip(r, *KM_CLIP)
        return (1.0 - r) ** 2 / (2.0 * r)

    ks = np.asarray(c) * k_over_s(np.asarray(r_a)) + (1.0 - np.asarray(c)) * k_over_s(np.asarray(r_b))
    return 1.0 + ks - np.sqrt(ks**2 + 2.0 * ks)


def km_mixtures(samples, *, concentrations=DEFAULT_KM_CONCENTRATIONS) -> np.ndarray:
    """All pairwise Kubelka-Munk mixtures of ``samples`` at the given concentrations.

    Deterministic (every unordered pair, every concentration): ``n (n - 1) / 2 * len(concentrations)``
    spectra of shape (61,).

    Parameters
    ----------
    samples : array_like (n, 61)
        Reflectances in [0, 1].
    concentrations : sequence of float
        Concentrations of the first paint of each pair, in (0, 1).
    """
    samples = np.asarray(samples, dtype=np.float64)
    conc = np.asarray(concentrations, dtype=np.float64)
    if np.any((conc <= 0) | (conc >= 1)):
        raise PaintscanError(f"km_mixtures: concentrations must lie in (0, 1), got {conc.tolist()}")
    pairs = np.array(list(combinations(range(len(samples)), 2)), dtype=np.intp).reshape(-1, 2)
    a, b = samples[pairs[:, 0]], samples[pairs[:, 1]]
    mixed = km_mix(a[:, None, :], b[:, None, :], conc[None, :, None])
    return mixed.reshape(-1, samples.shape[1])


@dataclass(frozen=True, eq=False)
class Prior:
    """A set of prior reflectances and the moments the estimators use.

    Parameters
    ----------
    samples : array_like (n, 61)
        Reflectance factors on ``conventions.WAVELENGTHS``.
    name : str
        What the prior is made of (recorded in the archive's provenance).

    Attributes
    ----------
    correlation : ndarray (61, 61)
        ``C = E[s s^T]`` (non-centred, Eq. 6).
    mean : ndarray (61,)
        ``E[s]``.
    covariance : ndarray (61, 61)
        ``E[(s - m)(s - m)^T]``.

    Examples
    --------
    >>> p = Prior(np.full((2, 61), 0.5), name="grey")
    >>> float(p.correlation[0, 0])
    0.25
    """

    samples: np.ndarray
    name: str = "custom"
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        samples = np.asarray(self.samples, dtype=np.float64)
        if samples.ndim != 2 or samples.shape[1] != WAVELENGTHS.size or len(samples) < 2:
            raise PaintscanError(f"prior {self.name!r}: samples must be (n >= 2, {WAVELENGTHS.size}), "
                                 f"got {samples.shape}")
        if not np.all(np.isfinite(samples)):
            raise PaintscanError(f"prior {self.name!r}: samples contain NaN or inf")
        object.__setattr__(self, "samples", samples)

    @cached_property
    def correlation(self) -> np.ndarray:
        return self.samples.T @ self.samples / len(self.samples)

    @cached_property
    def mean(self) -> np.ndarray:
        return self.samples.mean(axis=0)

    @cached_property
    def covariance(self) -> np.ndarray:
        d = self.samples - self.mean
        return d.T @ d / len(self.samples)

    def __len__(self) -> int:
        return len(self.samples)


def prior_from_sets(names, *, km_concentrations=DEFAULT_KM_CONCENTRATIONS) -> Prior:
    """A prior from measured sets of ``spectra.REFLECTANCE_SETS``, with their KM mixtures.

    Parameters
    ----------
    names : sequence of str
        Set names, e.g. ``("cie2017-tcs", "nist-cqs")``.
    km_concentrations : sequence of float or None
        Concentrations of the pairwise Kubelka-Munk mixtures added to the measured
        samples; ``None`` or ``()`` adds none.
    """
    names = tuple(names)
    unknown = [n for n in names if n not in REFLECTANCE_SETS]
    if unknown or not names:
        raise PaintscanError(f"unknown reflectance set(s) {unknown}; choose from: {', '.join(REFLECTANCE_SETS)}")
    measured = np.vstack([reflectance_set(n) for n in names])
    parts = [measured]
    label = "+".join(names)
    if km_concentrations:
        parts.append(km_mixtures(measured, concentrations=km_concentrations))
        label += f"+km{list(km_concentrations)}"
    return Prior(np.vstack(parts), name=label)


@lru_cache(maxsize=1)
def default_prior() -> Prior:
    """The built-in prior: ``DEFAULT_PRIOR_SETS`` and their pairwise KM mixtures (cached)."""
    return prior_from_sets(DEFAULT_PRIOR_SETS)


def as_prior(prior) -> Prior:
    """``None`` -> ``default_prior()``; a ``Prior`` as is; an (n, 61) array -> ``Prior``."""
    if prior is None:
        return default_prior()
    if isinstance(prior, Prior):
        return prior
    return Prior(np.asarray(prior, dtype=np.float64), name="array")
