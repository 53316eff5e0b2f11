"""Held-out evaluation and timing of the reflectance estimators (run by hand, ~1 min on 2 cores).

Every estimator of ``estimation.METHODS`` is scored on test spectra that its prior never saw:

- **development splits** (used to choose the default method and its constants): prior from one
  family of the default prior's own sets, test on the other family;
- **held-out test** (never used for a choice): the default prior (CIE 2017 + NIST CQS + CIE 1995
  and their KM mixtures) against the simulator's paints: the ColorChecker (BabelColor average),
  Kubelka-Munk mixtures of its patches, and the ColorChecker measured by Ohta.

Sensor model (as ``paintscan_dask.simulate.scanner``): H from CIE FL11 (white lamp) and CIE FL3.15
through a smooth blue filter, times the Nikon 5100 sensitivities. Each test spectrum is observed
at 8 directions on a flat surface: counts = gain (H s), the white paper (reflectance 0.9) reading
50000 DN; shot noise (full well 40000 e- at 65535 DN), read noise 3 DN, 16-bit rounding, for the
scan and for the white paper (a different white pixel per direction); then white normalisation
``rho = raw / white * (H s_white)``. That is ~0.6 % relative noise per observation at white and
more on dark paints. The pipeline's own ``combine_observations`` averages the 8 observations and
``noise_variance`` measures sigma^2 from their spread, as on a painting.

    python benchmarks/reflectance_estimators.py [--seed 0] [--calibration-error 0.0] [--noise-seeds 1]
    python benchmarks/reflectance_estimators.py --painting 384 7 same [--radius-mm 0.16]
    OPENBLAS_NUM_THREADS=1 python benchmarks/reflectance_estimators.py --timing 65536 [--repeats 5]
    OPENBLAS_NUM_THREADS=1 python benchmarks/reflectance_estimators.py --painting 1024 7 same --timing 512

``--painting SIZE SEED GEOMETRY`` instead simulates a scan set (``paintscan_dask.simulate``) and
runs this module's stage on it with the *other* stages replaced by the simulator's truth
(registration: the true affines; data selection: the true shadow/highlight/saturation masks;
normals: the true ones), then scores the estimate at the scan set's 20 spectro points.

``--noise-seeds K`` observes every test set K times with independent noise and scores all K x n
estimates (the sets are small: 24 to 99 spectra, so one draw of noise moves a mean RMSE by ~0.0005).

``--calibration-error e`` adds a smooth relative error of about e (rms) to the true responses
that the estimator does not know (a real scanner's responses are measured, not known).

``--timing N`` times the estimators (``estimate_reflectance``, one process, after one untimed
call that builds the cached indexes) on N pixels, each a different random KM mixture of
ColorChecker paints observed as above with 20 % of the observations dropped at random (the worst
case for ``local-wiener``, whose pixels share work by cell); with ``--painting`` instead on the
first N x N pixels of the simulated painting's shading-corrected band values. The methods run
interleaved ``--repeats`` times; the table gives the medians of wall and CPU time per pixel (CPU
time is the steadier one on a shared machine). Set ``OPENBLAS_NUM_THREADS=1`` for one core.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from paintscan_dask.kernels import estimation, shading
from paintscan_dask.stages import reflectance as stage
from paintscan_dask.evaluation import spectro
from paintscan_dask.model.colour import delta_e2000, rmse
from paintscan_dask.model.conventions import WAVELENGTHS, painting_light_vector
from paintscan_dask.model.instrument import response_matrix, responses_from_parts
from paintscan_dask.model.priors import default_prior, km_mix, prior_from_sets
from paintscan_dask.model.spectra import camera_sensitivities, illuminant_spd, reflectance_set

DIRECTIONS = np.arange(0, 360, 45)
WHITE_DN, WHITE_REFLECTANCE, FULL_WELL_E, READ_NOISE_DN, FULL_SCALE = 50000.0, 0.9, 40000.0, 3.0, 65535


def blue_filter(wl=WAVELENGTHS):
    return 0.12 + 0.88 / (1.0 + np.exp((wl - 500.0) / 30.0))


def scanner_H():
    lamps = [illuminant_spd("FL11"), illuminant_spd("FL3.15") * blue_filter()]
    return response_matrix(responses_from_parts(lamps, camera_sensitivities()))


def random_km_mixtures(samples, n, rng):
    pairs = np.array([rng.choice(len(samples), 2, replace=False) for _ in range(n)])
    conc = rng.uniform(0.25, 0.75, n)
    return km_mix(samples[pairs[:, 0]], samples[pairs[:, 1]], conc[:, None])


def expose(counts, rng):
    sigma = np.sqrt(np.clip(counts, 0, None) * FULL_SCALE / FULL_WELL_E + READ_NOISE_DN**2)
    return np.clip(np.rint(counts + sigma * rng.standard_normal(counts.shape)), 0, FULL_SCALE)


def observe(spectra, H, rng, *, calibration_error=0.0):
    """Simulated aligned stack (D, 2, 3, 1, n), valid, light for test spectra on a flat surface."""
    H_true = H
    if calibration_error:
        # smooth multiplicative error per band: a few random Gaussian bumps over the spectrum
        centres = rng.uniform(400, 700, (H.shape[0], 3))
        amp = rng.standard_normal((H.shape[0], 3))
        bumps = (amp[..., None] * np.exp(-0.5 * ((WAVELENGTHS - centres[..., None]) / 40.0) ** 2)).sum(1)
        bumps *= calibration_error / bumps.std(axis=1, keepdims=True)
        H_true = H * np.exp(bumps)
    white_hs = WHITE_REFLECTANCE * H.sum(axis=1)  # what the pipeline believes the white reads
    gain = WHITE_DN / (WHITE_REFLECTANCE * H_true.sum(axis=1))
    n, d = len(spectra), len(DIRECTIONS)
    counts = (spectra @ H_true.T) * gain  # (n, 6)
    raw = expose(np.broadcast_to(counts, (d, n, 6)), rng)
    white = expose(np.full((d, n, 6), WHITE_DN), rng)
    rho = raw / white * white_hs  # (D, n, 6)
    aligned = rho.reshape(d, n, 2, 3).transpose(0, 2, 3, 1)[:, :, :, None, :]
    valid = np.ones((d, 2, 1, n), bool)
    light = painting_light_vector(np.zeros((1, 2)), 45.0, DIRECTIONS[:, None])
    return aligned, valid, light


def evaluate(prior, tests, H, methods, rng, *, calibration_error=0.0, noise_seeds=1):
    """Score every method on every test set; with ``noise_seeds`` > 1 each set is observed that many
    times (independent noise) and the means and maxima are over all the estimates."""
    rows = []
    for test_name, spectra in tests.items():
        errors = {method: ([], [], 0.0) for method in methods}
        for _ in range(noise_seeds):
            aligned, valid, light = observe(spectra, H, rng, calibration_error=calibration_error)
            rho, count = shading.combine_observations(aligned, valid, None, light, 45.0)
            sigma2 = shading.noise_variance(aligned, valid, None, light, 45.0)
            for method in methods:
                # warm caches
                estimation.estimate_reflectance(rho, H, method=method, prior=prior, noise=sigma2, count=count)
                t0 = time.perf_counter()
                est = estimation.estimate_reflectance(rho, H, method=method, prior=prior, noise=sigma2, count=count)
                dt = time.perf_counter() - t0
                est = est[:, 0].T  # (n, 61)
                e_list, de_list, total = errors[method]
                e_list.append(rmse(est, spectra))
                de_list.append(delta_e2000(est, spectra))
                errors[method] = (e_list, de_list, total + dt)
        for method in methods:
            e_list, de_list, total = errors[method]
            e, de = np.concatenate(e_list), np.concatenate(de_list)
            rows.append((test_name, method, len(spectra), e.mean(), e.max(), de.mean(), de.max(),
                         1e6 * total / len(e)))
    return rows, sigma2


def table(title, rows):
    print(f"\n### {title}\n")
    print("| test set | method | n | mean RMSE | max RMSE | mean DE2000 | max DE2000 | us/px (rough) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.4f} | {r[4]:.4f} | {r[5]:.2f} | {r[6]:.2f} | {r[7]:.0f} |")


def time_methods(rho, count, sigma2, H, prior, methods, repeats, truth=None):
    """Median wall and CPU time per pixel of each method on rho (B, P), interleaved; mean RMSE if truth.

    rho is taken in float32, as the pipeline's kernel gets it from the archive's float32 ``aligned``.
    """
    rho = np.asarray(rho, dtype=np.float32)
    n = rho.shape[1]
    for method in methods:  # untimed: builds the cached indexes (local-wiener, adaptive-wiener)
        estimation.estimate_reflectance(rho, H, method=method, prior=prior, noise=sigma2, count=count)
    wall = {m: [] for m in methods}
    cpu = {m: [] for m in methods}
    est = {}
    for _ in range(repeats):
        for method in methods:
            t0, c0 = time.perf_counter(), time.process_time()
            est[method] = estimation.estimate_reflectance(rho, H, method=method, prior=prior, noise=sigma2, count=count)
            wall[method].append(time.perf_counter() - t0)
            cpu[method].append(time.process_time() - c0)
    rows = []
    for method in methods:
        e = rmse(est[method].T, truth).mean() if truth is not None else np.nan
        rows.append((method, n, 1e6 * np.median(wall[method]) / n, 1e6 * np.median(cpu[method]) / n,
                     1e6 * min(cpu[method]) / n, 1e6 * max(cpu[method]) / n, e))
    return rows


def timing_table(title, rows, repeats):
    import os

    print(f"\n### {title}\n")
    print(f"{repeats} interleaved repeats, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}\n")
    print("| method | pixels | wall us/px (median) | CPU us/px (median) | CPU us/px (min-max) | mean RMSE |")
    print("|---|---|---|---|---|---|")
    for m, n, w, c, lo, hi, e in rows:
        print(f"| {m} | {n} | {w:.2f} | {c:.2f} | {lo:.2f}-{hi:.2f} | {e:.4f} |")


def timing_pixels(n, rng, H):
    """n pixels, each a random KM mixture of ColorChecker paints, observed with 20 % dropped observations."""
    spectra = random_km_mixtures(reflectance_set("colorchecker"), n, rng)
    aligned, valid, light = observe(spectra, H, rng)
    valid &= rng.uniform(size=valid.shape) >= 0.2
    rho, count = shading.combine_observations(aligned, valid, None, light, 45.0)
    sigma2 = shading.noise_variance(aligned, valid, None, light, 45.0)
    return rho[:, 0], count[:, 0], sigma2, spectra


def evaluate_painting(size, seed, geometry, methods, radius_mm, workdir=None, timing=None, repeats=5):
    """Score the reflectance stage on a simulated painting, other stages replaced by truth.

    With ``timing`` (a side in px), instead time the estimators on that corner of the painting.
    """
    import tempfile
    from pathlib import Path

    import dask.array as da
    import tifffile
    import xarray as xr
    from scipy.ndimage import map_coordinates

    from paintscan_dask.io.scanset import load_scanset
    from paintscan_dask.simulate import simulate_scanset

    out = Path(workdir or tempfile.mkdtemp()) / f"sim{size}_{seed}_{geometry}"
    if not (out / "scanset.yaml").exists():
        simulate_scanset(out, size=size, seed=seed, geometry=geometry, tile=128)
    ss = load_scanset(out)
    truth = xr.open_zarr(out / "truth.zarr")
    H = response_matrix(ss.responses)
    white_hs = H @ ss.white_reflectance
    n_dir, n_lamp, n = len(ss.directions_deg), len(ss.lamps), ss.shape[0]
    aligned = np.full((n_dir, n_lamp, 3, n, n), np.nan, np.float32)
    valid = np.zeros((n_dir, n_lamp, n, n), bool)
    rr, cc = np.mgrid[0:n, 0:n].astype(float)
    bad = (truth.shadow | truth.highlight | truth.saturated).values
    for j, d in enumerate(ss.directions_deg):
        a = truth.affine.values[j]
        sc, sr = a[0, 0] * cc + a[0, 1] * rr + a[0, 2], a[1, 0] * cc + a[1, 1] * rr + a[1, 2]
        inside = (sc >= 0) & (sc <= n - 1) & (sr >= 0) & (sr <= n - 1)
        for k, lamp in enumerate(ss.lamp_names):
            raw = tifffile.imread(ss.scans[(d, lamp)].path).astype(np.float64)
            white = tifffile.imread(ss.white_for(d, lamp).path).astype(np.float64)
            norm = raw / white * white_hs[3 * k:3 * k + 3]  # white-normalised in the scanner frame
            for ch in range(3):
                warped = map_coordinates(norm[..., ch], [sr, sc], order=1, mode="nearest")
                aligned[j, k, ch] = np.where(inside, warped, np.nan)
            dropped = map_coordinates(bad[j, k].astype(float), [sr, sc], order=1, mode="nearest") > 0
            valid[j, k] = inside & ~dropped
    azimuths = np.array([lamp.azimuth_deg for lamp in ss.lamps])[None]
    light = painting_light_vector(azimuths, 45.0, truth.rotation_deg.values[:, None])
    cube = da.from_array(aligned, chunks=(n_dir, n_lamp, 3, 128, 128))
    sigma2 = stage.noise_model_dask(cube, valid, truth.normal.values, light).variance
    if timing:
        t = min(timing, n)
        rho, count = shading.combine_observations(aligned[..., :t, :t], valid[..., :t, :t], truth.normal.values[:, :t, :t],
                                             light)
        return time_methods(rho.reshape(len(rho), -1), count.reshape(len(count), -1), sigma2, H,
                            default_prior(), methods, repeats)
    rows = []
    for method in methods:
        for normal in (truth.normal.values, None):
            t0 = time.perf_counter()
            refl = stage.reflectance(cube, valid, normal, light, H, method=method, noise=sigma2).compute()
            dt = time.perf_counter() - t0
            res = spectro.spectro_point_errors(refl, ss.spectro_xy_mm, ss.spectro, pitch_mm=ss.pixel_pitch_mm,
                                          radius_mm=radius_mm)
            label = method + (" (shading-corrected)" if normal is not None else " (plain direction average)")
            rows.append((f"sim {size} seed {seed} {geometry}", label, int(np.isfinite(res.rmse).sum()),
                         res.mean_rmse, np.nanmax(res.rmse), res.mean_de2000, np.nanmax(res.de2000),
                         1e6 * dt / n**2))
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--calibration-error", type=float, default=0.0)
    parser.add_argument("--noise-seeds", type=int, default=1,
                        help="observe every test set this many times (independent noise); scores over all")
    parser.add_argument("--methods", nargs="*", default=list(estimation.METHODS))
    parser.add_argument("--skip-dev", action="store_true")
    parser.add_argument("--skip-test", action="store_true")
    parser.add_argument("--painting", nargs=3, metavar=("SIZE", "SEED", "GEOMETRY"))
    parser.add_argument("--radius-mm", type=float, default=0.16,
                        help="spectro disc radius (the simulator's uniform discs: min(0.6, side/60) mm)")
    parser.add_argument("--timing", type=int, metavar="N",
                        help="time the methods on N synthetic pixels (with --painting: an N x N corner)")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats of --timing")
    parser.add_argument("--workdir", help="where --painting simulates its scan set (default: a temporary folder)")
    args = parser.parse_args(argv)
    if args.painting:
        size, seed, geometry = int(args.painting[0]), int(args.painting[1]), args.painting[2]
        rows = evaluate_painting(size, seed, geometry, args.methods, args.radius_mm, workdir=args.workdir,
                                 timing=args.timing, repeats=args.repeats)
        if args.timing:
            timing_table(f"timing: simulated painting {size} px seed {seed} {geometry}, "
                         f"{min(args.timing, size)}^2 px corner", rows, args.repeats)
        else:
            table("simulated painting, spectro points", rows)
        return
    if args.timing:
        rng = np.random.default_rng(args.seed)
        H = scanner_H()
        rho, count, sigma2, spectra = timing_pixels(args.timing, rng, H)
        timing_table(f"timing: {args.timing} random KM mixtures of ColorChecker paints, seed {args.seed}",
                     time_methods(rho, count, sigma2, H, default_prior(), args.methods, args.repeats, spectra),
                     args.repeats)
        return
    rng = np.random.default_rng(args.seed)
    H = scanner_H()
    ce = args.calibration_error
    print(f"noise: shot (full well {FULL_WELL_E:.0f} e-) + read {READ_NOISE_DN} DN, 16 bit, white {WHITE_DN:.0f} DN "
          f"at reflectance {WHITE_REFLECTANCE}, 8 directions; calibration error {ce}; seed {args.seed}; "
          f"{args.noise_seeds} noise draw(s) per test set")

    if not args.skip_dev:
        fam_a, fam_b = ("cie2017-tcs",), ("nist-cqs", "cie1995-tcs")
        for prior_sets, test_sets in ((fam_a, fam_b), (fam_b, fam_a)):
            prior = prior_from_sets(prior_sets)
            measured = np.vstack([reflectance_set(n) for n in test_sets])
            tests = {"+".join(test_sets): measured,
                     "KM mixtures of " + "+".join(test_sets): random_km_mixtures(measured, 200, rng)}
            rows, s2 = evaluate(prior, tests, H, args.methods, rng, calibration_error=ce, noise_seeds=args.noise_seeds)
            table(f"development: prior {prior.name} ({len(prior)} spectra)", rows)

    if not args.skip_test:
        prior = default_prior()
        cc = reflectance_set("colorchecker")
        tests = {"colorchecker": cc,
                 "KM mixtures of colorchecker": random_km_mixtures(cc, 200, rng),
                 "colorchecker-ohta": reflectance_set("colorchecker-ohta")}
        rows, s2 = evaluate(prior, tests, H, args.methods, rng, calibration_error=ce, noise_seeds=args.noise_seeds)
        table(f"held-out test: default prior {prior.name} ({len(prior)} spectra)", rows)
        print(f"\nmeasured sigma^2 per band (last test set): {' '.join(f'{v:.2e}' for v in s2)}; "
              f"sigma relative to the white's signal: "
              f"{np.array2string(np.sqrt(s2) / (WHITE_REFLECTANCE * H.sum(1)), precision=4)}")


if __name__ == "__main__":
    main()
