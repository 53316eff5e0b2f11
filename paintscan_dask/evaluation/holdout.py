"""The held-out-direction check: predict a scan the estimates never saw, and compare it with that scan.

The scan set is run again without one direction ``j``; from that run's reflectance ``s`` and normals
``n``, the method's own model of the scanner (docs/method.md, Eqs. 2 and 5 with the Lambertian shading
of the shading correction) predicts what direction ``j`` recorded in band ``i`` of lamp ``k``:

    rho_pred = (H_i . s) * (n . l_jk) / cos(i_k)

with ``l_jk`` the light vector of direction ``j``'s registered rotation. The scan itself, white-normalised
and resampled into the painting frame through its registered affine (``stages.observations``), is the
measurement. Compared where the full run's selection kept the observation (no cast shadow, no highlight:
the model has neither) and inside the rectangle every direction covers. The paper could not make this
check: its estimates used every scan.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import dask
import dask.array as da
import numpy as np
import xarray as xr
import yaml
import zarr

from paintscan_dask import products
from paintscan_dask.errors import PaintscanError
from paintscan_dask.io.scanset import load_scanset
from paintscan_dask.kernels.shading import shading_factors

ERROR_BINS = np.concatenate([[0.0], np.geomspace(1e-4, 10.0, 501)])
"""Bin edges of the relative-error histograms; the medians read from them are good to 2.3 % of their
value (the bins' ratio, 10^(5/500))."""
ERROR_MAP = "relative_error.zarr"
MIN_SIGNAL = 0.01
"""Observations below this white-normalised value (1 % of the white paper) are left out: their relative
error is the noise floor's, not the model's."""


@dataclass(frozen=True)
class HoldoutScore:
    direction: float
    lamp: str
    median_relative_error: float
    p90_relative_error: float
    median_signed_error: float
    observations: int


def holdout_scanset(scanset_path, direction: float, out) -> Path:
    """A copy of a scan set without ``direction``: its files hard-linked (copied across file systems),
    ``scanset.yaml`` rewritten; refused for the reference direction, which defines the painting frame."""
    scanset = load_scanset(scanset_path)
    if direction not in scanset.directions_deg:
        raise PaintscanError(f"{scanset.root}: no direction {direction:g} (it has "
                             f"{', '.join(f'{d:g}' for d in scanset.directions_deg)})")
    if direction == scanset.reference_direction:
        raise PaintscanError(f"{scanset.root}: direction {direction:g} is the reference, whose frame is the "
                             "painting frame; hold out another one")
    out = Path(out)
    if not (out / "scanset.yaml").is_file():
        shutil.rmtree(out, ignore_errors=True)

        def link(source, target):
            try:
                os.link(source, target)
            except OSError:
                shutil.copy2(source, target)

        shutil.copytree(scanset.root, out, copy_function=link, ignore=shutil.ignore_patterns("scanset.yaml"))
        spec = yaml.safe_load((scanset.root / "scanset.yaml").read_text())
        spec["directions_deg"] = [d for d in spec["directions_deg"] if float(d) != float(direction)]
        (out / "scanset.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    return out


def predicted_observations(reflectance, normal, H, light, incidence_deg) -> np.ndarray:
    """Kernel: (lamp, channel, y, x) white-normalised values the scanner would record, from reflectance
    (61, y, x), unit normals (3, y, x), H (lamps * 3, 61), light vectors (lamp, 3) and incidences (lamp,)."""
    lamps = light.shape[0]
    bands = np.einsum("bw,wyx->byx", H, np.asarray(reflectance, dtype=np.float64))
    shading = shading_factors(normal, light[None], incidence_deg)[0]
    return bands.reshape(lamps, 3, *bands.shape[1:]) * shading[:, None]


def _histograms(predicted, observed, keep) -> np.ndarray:
    """(lamp, 3, bins) counts: |relative error|, and the magnitudes of the over- and the under-predictions."""
    lamps = predicted.shape[0]
    out = np.zeros((lamps, 3, len(ERROR_BINS) - 1), np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        relative = (predicted - observed) / observed
    for k in range(lamps):
        use = keep[k][None] & np.isfinite(relative[k]) & (observed[k] >= MIN_SIGNAL)
        values = relative[k][use]
        out[k, 0] = np.histogram(np.abs(values), ERROR_BINS)[0]
        out[k, 1] = np.histogram(values[values >= 0], ERROR_BINS)[0]  # over-predicted
        out[k, 2] = np.histogram(-values[values < 0], ERROR_BINS)[0]  # under-predicted
    return out


def relative_error_map(predicted, observed, keep) -> np.ndarray:
    """Kernel: (y, x) mean |relative error| over the lamps and channels of the compared observations;
    NaN where none is compared."""
    with np.errstate(invalid="ignore", divide="ignore"):
        relative = np.abs(predicted - observed) / observed
    use = keep[:, None] & np.isfinite(relative) & (observed >= MIN_SIGNAL)
    with np.errstate(invalid="ignore"):
        return (np.where(use, relative, 0.0).sum(axis=(0, 1)) / use.sum(axis=(0, 1))).astype(np.float32)


def _quantile(counts, q: float) -> float:
    cdf = np.cumsum(counts)
    if cdf[-1] == 0:
        return float("nan")
    i = int(np.searchsorted(cdf, q * cdf[-1]))
    return float(np.sqrt(max(ERROR_BINS[i], 1e-12) * ERROR_BINS[i + 1])) if i else float(ERROR_BINS[1] / 2)


def _signed_median(over, under) -> float:
    """The median of the signed relative error from the histograms of its two signs' magnitudes."""
    total = over.sum() + under.sum()
    if total == 0:
        return float("nan")
    half = total / 2
    if under.sum() > half:  # the median is negative: count from the most negative up
        return -_quantile(under, 1 - half / under.sum())
    return _quantile(over, (half - under.sum()) / over.sum())


def compare(full_archive, holdout_archive, direction: float, *, error_map=None) -> list[HoldoutScore]:
    """Scores per lamp of the held-out direction's prediction against its scan (module docstring).

    ``error_map``, a path, gets a Zarr array (y, x) float32 on the painting frame: per pixel the mean
    |relative error| over the lamps and channels compared (``relative_error_map``), NaN elsewhere.
    """
    from paintscan_dask.stages.observations import observations

    full = xr.open_zarr(full_archive)
    held = xr.open_zarr(holdout_archive)
    j = list(full.direction.values).index(direction)
    obs = observations(full_archive)
    x0, y0, x1, y1 = products.painting_extent(full)
    ys = slice(int(np.ceil(y0 / obs.pitch_mm)), int(np.floor(y1 / obs.pitch_mm)) + 1)
    xs = slice(int(np.ceil(x0 / obs.pitch_mm)), int(np.floor(x1 / obs.pitch_mm)) + 1)
    if (held.sizes["y"], held.sizes["x"]) != (full.sizes["y"], full.sizes["x"]):
        raise PaintscanError(f"{holdout_archive}: its painting frame is not that of {full_archive}")
    observed = obs.aligned[j][:, :, ys, xs].rechunk({0: -1, 1: -1})
    chunks = observed.chunks[2:]
    keep = obs.valid[j][:, ys, xs].rechunk(((observed.shape[0],),) + chunks)
    reflectance = held.reflectance.data[:, ys, xs].rechunk(((61,),) + chunks)
    normal = held.normal.data[:, ys, xs].rechunk(((3,),) + chunks)
    light, incidence, H = obs.light[j], obs.incidence_deg, obs.H

    target = None
    if error_map is not None:
        # the painting frame's chunks: each block of the crop lies inside one, so no chunk has two writers
        target = str(error_map)
        zarr.create_array(target, shape=(full.sizes["y"], full.sizes["x"]), chunks=obs.valid.chunksize[-2:],
                          dtype=np.float32, fill_value=np.nan, overwrite=True, dimension_names=("y", "x"),
                          attributes={"long_name": f"mean |relative error| of direction {direction:g} predicted "
                                                   "without it", "units": "1", "pixel_pitch_mm": obs.pitch_mm})
    starts = [np.cumsum((s.start,) + c[:-1]) for s, c in zip((ys, xs), chunks)]

    def block(observed, keep, reflectance, normal, r0, c0):
        predicted = predicted_observations(reflectance, normal, H, light, incidence)
        observed, keep = np.asarray(observed, np.float64), np.asarray(keep)
        if target is not None:
            errors = relative_error_map(predicted, observed, keep)
            zarr.open_array(target, mode="r+")[r0:r0 + errors.shape[0], c0:c0 + errors.shape[1]] = errors
        return _histograms(predicted, observed, keep)

    tasks = [dask.delayed(block)(observed.blocks[0, 0, bi, bj], keep.blocks[0, bi, bj],
                                 reflectance.blocks[0, bi, bj], normal.blocks[0, bi, bj],
                                 int(starts[0][bi]), int(starts[1][bj]))
             for bi in range(len(chunks[0])) for bj in range(len(chunks[1]))]
    counts = sum(dask.compute(*tasks))
    return [HoldoutScore(direction=float(direction), lamp=str(lamp),
                         median_relative_error=_quantile(counts[k, 0], 0.5),
                         p90_relative_error=_quantile(counts[k, 0], 0.9),
                         median_signed_error=_signed_median(counts[k, 1], counts[k, 2]),
                         observations=int(counts[k, 0].sum()))
            for k, lamp in enumerate(full.lamp.values)]


def run_holdout(scanset_path, full_archive, direction: float, out, *, progress=None) -> list[HoldoutScore]:
    """Hold ``direction`` out of the scan set, run the default workflow on the rest into ``out/archive.zarr``
    (resumed if there), compare with ``full_archive`` and write ``out/holdout.json`` and the per-pixel
    error map ``out/relative_error.zarr``."""
    from paintscan_dask.pipeline import run

    out = Path(out)
    scanset = holdout_scanset(scanset_path, direction, out / "scanset")
    archive = run(scanset, out / "archive.zarr", progress=progress)
    with dask.config.set(scheduler="threads"):
        scores = compare(full_archive, archive, direction, error_map=out / ERROR_MAP)
    (out / "holdout.json").write_text(json.dumps([asdict(s) for s in scores], indent=1))
    return scores
