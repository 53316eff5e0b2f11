"""What each stage's kernel costs per pixel, on one block of a finished archive (run by hand).

    python benchmarks/kernel_costs.py ARCHIVE [--repeats 3] [--checkouts OLD NEW] [--clock cpu] [--compile]

Times each per-block kernel of the default workflow on the central 512 x 512 px block of the
painting, on one core (BLAS limited to one thread), and prints seconds per block and core-us per
pixel of painting:

- warp: ``warp``'s block function, every direction (it reads its raw and white windows itself);
- warp-read: of which the reads of those windows alone (``raw`` and ``white_raw``, as the block
  function slices them; not counted again in the total);
- select: ``select_observations`` on the block plus its halo, with the archive's ``valid`` attrs;
- normals: ``normals_from_observations``;
- reflectance: ``reflectance_and_sd_kernel`` (the estimate and its sd, as the stage ``estimate`` runs
  them) with the archive's noise attrs; ``reflectance_kernel`` in a checkout without it;
- height: ``robust_poisson`` of the 768 px window around the block (the stage's overlap).

Inputs are read before the clock starts (except the warp's windows). Each kernel runs once
before it is timed: the compiled (numba) kernels load from their cache, or compile, on their
first call in a process (``--compile`` times that first call instead, with an empty cache).
Registration is one global fit, not a per-block kernel: its time is the ``register`` entry of the
archive's stage timings.

``--clock cpu`` counts the process's CPU seconds instead of wall seconds. ``--checkouts OLD NEW``
runs the measurement once per checkout (``PYTHONPATH`` set to each), alternating ``--repeats``
times, and prints the medians side by side with their ratio: the machine is shared, so only
figures measured together compare.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

BLOCK = 512
WINDOW = 768
KERNELS = ("warp", "warp-read", "select", "normals", "reflectance", "height")


def measure(archive: str, first_call: bool = False, clock: str = "wall") -> dict:
    """Seconds of each kernel on the central block, once (``first_call``: its first call in the process;
    ``clock="cpu"``: the process's CPU seconds, all threads, rather than the wall clock)."""
    import zarr

    from paintscan_dask.kernels import photometric_stereo as normals, selection as select
    from paintscan_dask.kernels import integration
    from paintscan_dask.stages import warp
    from paintscan_dask.kernels.resampling import SUPPORT_PX, source_window
    from paintscan_dask.kernels import shading
    from paintscan_dask.model.priors import as_prior
    from paintscan_dask.stages.observations import observations

    group = zarr.open_group(archive, mode="r", use_consolidated=False)
    obs = observations(archive)
    rows, cols = obs.aligned.shape[-2:]
    r0, c0 = (rows - BLOCK) // 2, (cols - BLOCK) // 2
    block = (slice(r0, r0 + BLOCK), slice(c0, c0 + BLOCK))
    halo = select.halo_px("lambertian", {})
    haloed = (slice(r0 - halo, r0 + BLOCK + halo), slice(c0 - halo, c0 + BLOCK + halo))
    aligned = np.asarray(obs.aligned[(Ellipsis,) + block])
    valid = np.asarray(obs.valid[(Ellipsis,) + block])
    normal = np.asarray(group["normal"][(slice(None),) + block])
    path, affines, signal, (n_dir, n_lamp, scan_rows, scan_cols) = warp._archive_inputs(archive)
    if "aligned" in group:
        a_halo = np.asarray(group["aligned"][(Ellipsis,) + haloed])
        s_halo = np.asarray(group["saturated"][(Ellipsis,) + haloed])
    else:  # the default workflow's archive: the observations were not stored
        a_halo, s_halo = warp.warped_window(path, affines, signal, (scan_rows, scan_cols), *haloed)
        a_halo = a_halo.astype(warp.DEFAULT_DTYPE)
    valid_attrs = dict(group["valid"].attrs)
    select_params = {k: valid_attrs[k] for k in ("threshold", "noise", "dark", "halo")}
    refl_attrs = dict(group["reflectance"].attrs)
    noise = np.asarray(refl_attrs["noise_variance"], float)
    noise_dof = np.asarray([float(v) for v in refl_attrs["noise_dof"]])
    prior = as_prior(None)
    weights = normals.luminance_weights(obs.H, n_lamps=obs.light.shape[1])
    if hasattr(shading, "reflectance_and_sd_kernel"):
        from paintscan_dask.stages.spectro_points import SD_WAVELENGTH_INDEX

        def reflectance(*args, **kwargs):
            return shading.reflectance_and_sd_kernel(*args, covariance=prior.covariance,
                                                     wavelength_index=SD_WAVELENGTH_INDEX, **kwargs)
    else:
        reflectance = shading.reflectance_kernel
    pitch = float(group.attrs["pixel_pitch_mm"])
    w0, w1 = (rows - WINDOW) // 2, (cols - WINDOW) // 2
    p, q = integration.gradients_from_normals(np.asarray(group["normal"][:, w0:w0 + WINDOW, w1:w1 + WINDOW]))
    scale = integration.residual_scale_um(p, q, pitch_mm=pitch)

    warp_block = warp._block_function(path, affines, signal, (scan_rows, scan_cols), warp.DEFAULT_KERNEL,
                                      warp.DEFAULT_DTYPE, "warped")
    location = {None: {"array-location": [(0, n_dir), (0, n_lamp), (0, 4), (r0, r0 + BLOCK), (c0, c0 + BLOCK)]}}
    raw, white = group["raw"], group["white_raw"]

    def read_windows():
        for j, affine in enumerate(affines):
            wr0, wr1, wc0, wc1 = source_window(affine, *block, (scan_rows, scan_cols),
                                               SUPPORT_PX[warp.DEFAULT_KERNEL] + 1)
            raw[j, :, :, wr0:wr1, wc0:wc1]
            (white[j] if white.ndim == 5 else white)[..., wr0:wr1, wc0:wc1]

    kernels = {
        "warp": lambda: warp_block(block_info=location),
        "warp-read": read_windows,
        "select": lambda: select.select_observations(a_halo, obs.light, s_halo, method="lambertian", **select_params),
        "normals": lambda: normals.normals_from_observations(aligned, valid, obs.light, weights=weights),
        "reflectance": lambda: reflectance(
            aligned, valid, normal, obs.light, obs.H, incidence_deg=obs.incidence_deg, prior=prior, noise=noise,
            noise_dof=noise_dof, metric_noise=noise / aligned.shape[0]),
        "height": lambda: integration.robust_poisson(p, q, pitch_mm=pitch, scale_um=scale),
    }
    seconds = {}
    for name in KERNELS:
        if not first_call:
            kernels[name]()  # the reflectance prior's local-Wiener index, numba's cache: once per process
        timer = time.process_time if clock == "cpu" else time.perf_counter
        start = timer()
        kernels[name]()
        seconds[name] = timer() - start
    return seconds


def one_core_env(pythonpath: str | None = None) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    return env


def run_once(archive: str, pythonpath: str | None, first_call: bool = False, clock: str = "wall") -> dict:
    env = one_core_env(pythonpath)
    with tempfile.TemporaryDirectory() as cache:
        if first_call:
            env["NUMBA_CACHE_DIR"] = cache
        out = subprocess.run([sys.executable, __file__, archive, "--once", "--clock", clock]
                             + ["--compile"] * first_call, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def per_pixel_us(seconds: float) -> float:
    return seconds / BLOCK**2 * 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("archive")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--checkouts", nargs=2, metavar=("OLD", "NEW"), help="two source trees to compare")
    ap.add_argument("--compile", action="store_true",
                    help="time each kernel's first call in a process with an empty numba cache")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall seconds, or the process's CPU seconds (steadier on a shared machine)")
    ap.add_argument("--once", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.once:
        print(json.dumps(measure(args.archive, first_call=args.compile, clock=args.clock)))
        return
    trees = args.checkouts or [None]
    runs = {tree: [] for tree in trees}
    for _ in range(args.repeats):
        for tree in trees:
            runs[tree].append(run_once(args.archive, tree, first_call=args.compile, clock=args.clock))
    medians = {tree: {k: statistics.median(r[k] for r in runs[tree]) for k in KERNELS} for tree in trees}
    print(f"medians of {args.repeats}, one {BLOCK} px block, one core, {args.clock} clock; "
          "core-us per pixel of painting" + (", first calls (numba compiles)" if args.compile else ""))
    header = "kernel".ljust(12) + "".join(f"{'s':>9}{'us/px':>9}" for _ in trees)
    print(header + ("      new/old" if len(trees) == 2 else ""))
    for name in (*KERNELS, "total"):
        row = [sum(v for k, v in m.items() if k != "warp-read") if name == "total" else m[name]
               for m in medians.values()]
        line = name.ljust(12) + "".join(f"{s:9.3f}{per_pixel_us(s):9.2f}" for s in row)
        print(line + (f"{row[1] / row[0]:13.2f}" if len(row) == 2 else ""))
    if args.checkouts:
        print("checkouts: " + " | ".join(args.checkouts))


if __name__ == "__main__":
    main()
