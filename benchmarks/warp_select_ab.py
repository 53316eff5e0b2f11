"""The warp and select kernels against their former code paths, alternating in one process (run by hand).

    python benchmarks/warp_select_ab.py ARCHIVE [--repeats 9]

On the central 512 x 512 px block of a finished archive (as ``benchmarks/kernel_costs.py``), one core,
CPU seconds, the former and the new code alternating so that both see the same load:

- warp: the warp stage's block function (reads its windows), the former one casting a concatenated
  float32 cube, with ``resampling.warp_steps`` (the former linear path, kept as the reference)
  in place of the one-pass ``bilinear_warp``;
- warp-compute: the same without the reads (every direction's window read once beforehand);
- select: ``select_observations`` on the block plus its halo, with ``ndimage.median_filter`` in
  place of ``selection.median_filter_numba``.

Prints min and median seconds per block, core-us per pixel and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import zarr
from scipy import ndimage

from paintscan_dask.kernels import resampling, selection
from paintscan_dask.stages import warp

BLOCK = 512


def former_paths(former: bool, fused=resampling.bilinear_warp, median_filter=selection.median_filter_numba):
    """Swap the former code paths in (``former``) or out."""
    resampling.bilinear_warp = (lambda *a: resampling.warp_steps(*a, kernel="linear")) if former else fused
    selection.median_filter_numba = ((lambda image, size: ndimage.median_filter(image, size=size, mode="nearest"))
                                     if former else median_filter)


def kernels(archive):
    """{name: {former: callable}} on the archive's central block."""
    group = zarr.open_group(archive, mode="r", use_consolidated=False)
    path, affines, signal, (_, _, scan_rows, scan_cols) = warp._archive_inputs(archive)
    scan = (scan_rows, scan_cols)
    rows, cols = group["normal"].shape[-2:]
    r0, c0 = (rows - BLOCK) // 2, (cols - BLOCK) // 2
    block = (slice(r0, r0 + BLOCK), slice(c0, c0 + BLOCK))
    halo = selection.halo_px("lambertian", {})
    haloed = (slice(r0 - halo, r0 + BLOCK + halo), slice(c0 - halo, c0 + BLOCK + halo))
    attrs = dict(group["valid"].attrs)
    params = {k: attrs[k] for k in ("threshold", "noise", "dark", "halo")}
    light = np.asarray(group["light"][...])
    a_halo, s_halo = warp.warped_window(path, affines, signal, scan, *haloed)
    a_halo = a_halo.astype(warp.DEFAULT_DTYPE)
    raw, white = group["raw"], group["white_raw"]
    windows = []
    for j, affine in enumerate(affines):
        w0, w1, v0, v1 = resampling.source_window(affine, *block, scan, resampling.SUPPORT_PX["linear"] + 1)
        origin = (r0, c0, w0, v0)
        white_window = (white[j] if white.ndim == 5 else white)[..., w0:w1, v0:v1]
        windows.append((raw[j, :, :, w0:w1, v0:v1], white_window, signal, origin, affine, *block, scan))
    new_block = warp._block_function(path, affines, signal, scan, "linear", warp.DEFAULT_DTYPE, "warped")
    location = {None: {"array-location": [(0, len(affines)), (0, len(signal)), (0, 4), (r0, r0 + BLOCK),
                                          (c0, c0 + BLOCK)]}}

    def former_block():
        rho, sat = warp.warped_window(path, affines, signal, scan, *block)
        return np.concatenate([rho, sat[:, :, None]], axis=2).astype(warp.DEFAULT_DTYPE)

    def select():
        return selection.select_observations(a_halo, light, s_halo, method="lambertian", **params)

    return {"warp": {True: former_block, False: lambda: new_block(block_info=location)},
            "warp-compute": {True: lambda: [resampling.warp_steps(*w, kernel="linear") for w in windows],
                             False: lambda: [resampling.bilinear_warp(*w) for w in windows]},
            "select": {True: select, False: select}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("archive")
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    fused, median_filter = resampling.bilinear_warp, selection.median_filter_numba
    runs = kernels(args.archive)
    seconds = {(name, former): [] for name in runs for former in (True, False)}
    for repeat in range(args.repeats + 1):  # the first round loads numba's cache
        for name, versions in runs.items():
            for former in (True, False):
                former_paths(former, fused, median_filter)
                start = time.process_time()
                versions[former]()
                if repeat:
                    seconds[name, former].append(time.process_time() - start)
    former_paths(False, fused, median_filter)
    print(f"CPU s per {BLOCK} px block, min / median of {args.repeats}, former and new code alternating")
    for name in runs:
        old, new = (statistics.median(seconds[name, f]) for f in (True, False))
        print(f"{name:13s} former {min(seconds[name, True]):.3f} / {old:.3f}   new {min(seconds[name, False]):.3f}"
              f" / {new:.3f}   us/px {old / BLOCK**2 * 1e6:.2f} -> {new / BLOCK**2 * 1e6:.2f}   new/former {new / old:.2f}")


if __name__ == "__main__":
    main()
