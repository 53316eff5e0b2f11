"""The painting-adapted prior and the reflectance's sd, scored on finished archives (run by hand).

    python benchmarks/reflectance_adaptation.py SCANSET ARCHIVE [SCANSET ARCHIVE ...]

For each archive of a default run (``reflectance.adapt`` on): the spectro points scored by the
archive's held-out estimates (``spectro_held_out``: each point's estimate with the prior adapted
to the other points) against the library prior's estimates at the same discs, recomputed here
from the archive's observations with the noise model the run measured (what ``adapt=false``
stores); the mean signed error at 400 and 700 nm; and, with the scan set's truth, the share of
(pixel, wavelength) samples whose true reflectance lies within +-1 ``reflectance_sd``. Prints a
Markdown table (docs/accuracy.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

from paintscan_dask.evaluation.metrics import default_edge_px, painting_mask, sd_coverage
from paintscan_dask.evaluation.spectro import disc_window, sample_discs
from paintscan_dask.kernels.shading import reflectance_kernel
from paintscan_dask.model.colour import delta_e2000, rmse
from paintscan_dask.stages.observations import observations, stored
from paintscan_dask.stages.spectro_points import read_points


def library_estimates(archive) -> np.ndarray:
    """The library prior's estimate (n, 61) at each spectro point's disc, as ``adapt=false`` gives it."""
    ds = xr.open_zarr(archive)
    points = read_points(archive)
    obs = observations(archive, dtype="float32")
    normal = stored(zarr.open_group(str(archive), mode="r", use_consolidated=False), "normal")
    noise = np.asarray(ds.reflectance.attrs["noise_variance"], dtype=np.float64)
    dof = np.array([np.inf if v == "inf" else v for v in ds.reflectance.attrs["noise_dof"]], dtype=np.float64)
    out = np.full(points.measured.shape, np.nan)
    for i, (x, y) in enumerate(points.xy_mm):
        win = disc_window(x, y, pitch_mm=points.pitch_mm, radius_mm=points.radius_mm, shape=obs.aligned.shape[-2:])
        if win is None:
            continue
        ys, xs = win
        s = reflectance_kernel(obs.aligned[..., ys, xs].compute(), obs.valid[..., ys, xs].compute(),
                               normal[:, ys, xs].compute(), obs.light, obs.H, incidence_deg=obs.incidence_deg,
                               noise=noise, noise_dof=dof, metric_noise=noise / obs.aligned.shape[0])
        local = [(points.xy_mm[i, 0] - xs.start * points.pitch_mm, points.xy_mm[i, 1] - ys.start * points.pitch_mm)]
        out[i] = sample_discs(s, local, pitch_mm=points.pitch_mm, radius_mm=points.radius_mm)[0]
    return out


def scores(estimate, measured) -> dict:
    error = estimate - measured
    return {"rmse": float(np.nanmean(rmse(estimate, measured))), "de": float(np.nanmean(delta_e2000(estimate, measured))),
            "bias400": float(np.nanmean(error[:, 0])), "bias700": float(np.nanmean(error[:, -1]))}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="+", help="SCANSET ARCHIVE pairs")
    args = parser.parse_args(argv)
    if len(args.pairs) % 2:
        parser.error("give SCANSET ARCHIVE pairs")
    print("| archive | points | library prior RMSE / DE2000 / error at 400, 700 nm | adapted, held out | ratio "
          "| sd coverage all / ends / 450-650 nm |")
    print("|---|---|---|---|---|---|")
    for scanset, archive in zip(args.pairs[::2], args.pairs[1::2]):
        ds = xr.open_zarr(archive)
        measured = ds.spectro_reflectance.values
        before = scores(library_estimates(archive), measured)
        after = scores(ds.spectro_held_out.values, measured)
        cover = ""
        truth_path = Path(scanset) / "truth.zarr"
        if truth_path.exists():
            truth = xr.open_zarr(truth_path)
            c = sd_coverage(ds, truth, painting_mask(truth, edge_px=default_edge_px(truth.paint.shape)))
            cover = f"{100 * c['all']:.1f} / {100 * c['ends']:.1f} / {100 * c['middle']:.1f} %"

        def cell(s):
            return f"{s['rmse']:.4f} / {s['de']:.2f} / {s['bias400']:+.3f}, {s['bias700']:+.3f}"

        print(f"| {Path(archive).name} | {len(measured)} | {cell(before)} | {cell(after)} | "
              f"{after['rmse'] / before['rmse']:.2f} | {cover} |", flush=True)


if __name__ == "__main__":
    main()
