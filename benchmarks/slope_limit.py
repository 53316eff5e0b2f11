"""Height error of finished archives against their truth, for several slope limits (run by hand).

    python benchmarks/slope_limit.py ARCHIVE SCANSET [ARCHIVE SCANSET ...] --limits 80 85

Integrates each archive's normals in memory (``height_global``, the reference of the tiled
stage; a 2048 px painting needs about 3 GiB) with its laser points, once per ``max_slope_deg``,
and prints the mean / largest height error (um) over the painting away from its edge
(``evaluate.table1``'s mask).
"""

from __future__ import annotations

import argparse

import numpy as np
import xarray as xr
import zarr

from paintscan_dask.evaluation.metrics import default_edge_px, painting_mask
from paintscan_dask.kernels.integration import gradients_from_normals
from paintscan_dask.stages.height import height_global


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="+", help="ARCHIVE SCANSET pairs (the scan set holds truth.zarr)")
    parser.add_argument("--limits", type=float, nargs="+", default=[80.0, 85.0])
    args = parser.parse_args(argv)
    if len(args.pairs) % 2:
        parser.error("give ARCHIVE SCANSET pairs")
    print("archive " + " ".join(f"{f'{limit:g} deg':>16s}" for limit in args.limits))
    for archive, scanset in zip(args.pairs[::2], args.pairs[1::2]):
        group = zarr.open_group(archive, mode="r")
        truth = xr.open_zarr(f"{scanset}/truth.zarr")
        laser = np.column_stack([group[k][...] for k in ("laser_x", "laser_y", "laser_height")])
        mask = np.asarray(painting_mask(truth, edge_px=default_edge_px(truth.paint.shape)))
        normal = np.asarray(group["normal"][...], dtype=np.float64)
        cells = []
        for limit in args.limits:
            p, q = gradients_from_normals(normal, max_slope_deg=limit)
            z, _ = height_global(p, q, pitch_mm=float(group.attrs["pixel_pitch_mm"]), laser=laser)
            error = np.abs(z - truth.height.values)[mask]
            cells.append(f"{error.mean():7.2f} / {error.max():5.0f}")
        print(archive, " ".join(f"{c:>16s}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
