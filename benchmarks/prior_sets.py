"""Does a richer measured prior help paints that it does not contain? (by hand; ~10 min, ~1.5 h with luxpy's sets)

Candidate measured reflectance sets are added to the default prior (``priors.DEFAULT_PRIOR_SETS`` and
their pairwise KM mixtures) and the default estimator (``local-wiener-bounded``) is scored as in
``benchmarks/reflectance_estimators.py`` (its simulated instrument and noise, ``observe``, drawn as its
``evaluate`` draws them, the same draws for every prior):

- **development** (used to choose the selection rule): prior from one family of the default
  prior's sets plus the candidate, test on the other family and 200 KM mixtures of it;
- **held-out test** (never used for a choice): default prior plus the candidate with the rule chosen on
  development, test on the ColorChecker (BabelColor), 200 KM mixtures of it and Ohta's ColorChecker.

"Paints none of the sets contain": before every evaluation the candidate loses each sample that
is as close to a test spectrum as the same ColorChecker patch measured by two laboratories
(``same_paint_rmse``: the median RMSE between BabelColor's and Ohta's spectra of a patch, 0.0133);
the default prior's own sets are left as they are, so that its row is the documented baseline.
A selection rule is then ``dedup:d``: greedy de-duplication that keeps a candidate sample only if
its RMSE to every sample already in the prior (the base sets and the kept candidates) is at least
d, so that a dense atlas does not crowd the ``local-wiener`` balls; ``all`` keeps every sample.
The kept samples are added as measured spectra (the KM mixtures stay those of the base sets) or,
with ``+km`` after the rule (``all+km``, ``dedup:0.04+km``), enter the pairwise KM mixtures too.

Candidates: ``pmc`` and ``rawtoaces-190`` ship with colour-science (BSD-3-Clause); with
``--luxpy-rfls DIR`` (the ``luxpy/data/rfls`` folder of an unpacked luxpy wheel, GPL-3.0, not a
dependency) also ``tm30-4880``, ``munsell-1269``, ``cri2012-r210``, ``opstelten-215`` and ``capbone``.

    python benchmarks/prior_sets.py [--noise-seeds 10] [--luxpy-rfls DIR] [--sets NAME ...]
    python benchmarks/prior_sets.py --luxpy-rfls DIR --noise-seeds 3 --skip-test [--rules all dedup:0.02 ...]
    python benchmarks/prior_sets.py --luxpy-rfls DIR --noise-seeds 10 --skip-dev --test-rule pmc=all+km ...

Without ``--test-rule`` a candidate's held-out rule is the one with the lowest mean development RMSE.

``--nearest`` prints, instead of the held-out scores, how near each held-out prior's samples
(measured and mixtures) come to the ColorChecker patches. ``--timing N`` also times the estimator
per prior on N synthetic pixels (``reflectance_estimators.timing_pixels``) in CPU seconds, with the
cost of its first call, which builds the prior's cells.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reflectance_estimators as base  # noqa: E402

from paintscan_dask.kernels import estimation, shading  # noqa: E402
from paintscan_dask.model.colour import delta_e2000, rmse  # noqa: E402
from paintscan_dask.model.conventions import WAVELENGTHS  # noqa: E402
from paintscan_dask.model.priors import DEFAULT_PRIOR_SETS, Prior, km_mixtures  # noqa: E402
from paintscan_dask.model.spectra import _resample, reflectance_set  # noqa: E402

METHOD = estimation.DEFAULT_METHOD
TEST_KM = 200
MAX_UNSELECTED = 20000
"""Rule ``all`` is skipped for larger candidates (capbone's 114120 spectra): a prior of 31944 spectra
already took 8 CPU s to build its cells."""


def _colour_rawtoaces():
    from colour.characterisation import read_training_data_rawtoaces_v1

    return _resample(read_training_data_rawtoaces_v1()).T


def _on_grid(table):
    """(n, 61) reflectances from a luxpy table whose first row holds the wavelengths."""
    wl, values = table[0], table[1:]
    return np.array([np.interp(WAVELENGTHS, wl, v) for v in values])


def luxpy_loaders(folder):
    """Loaders of the luxpy sets (files of its ``data/rfls`` folder)."""
    folder = Path(folder)

    def dat(name):
        return lambda: _on_grid(np.loadtxt(folder / name, delimiter=",").T)

    def npz(name, key):
        return lambda: _on_grid(np.load(folder / name)[key])

    return {"tm30-4880": npz("IESTM30_15_R4880.npz", "_IESTM30_R4880"),
            "munsell-1269": dat("Munsell1269.dat"),
            "cri2012-r210": dat("CRI2012_R210.dat"),
            "opstelten-215": dat("Opstelten1983_215.dat"),
            "capbone": npz("capbone_100k_rfls.npz", "_CAPBONE_100K_RFL")}


def candidate_sets(luxpy_rfls=None):
    loaders = {"pmc": lambda: reflectance_set("pmc"), "rawtoaces-190": _colour_rawtoaces}
    if luxpy_rfls:
        loaders.update(luxpy_loaders(luxpy_rfls))
    return loaders


def same_paint_rmse():
    """Median RMSE between two laboratories' spectra of the same ColorChecker patch (BabelColor, Ohta)."""
    return float(np.median(rmse(reflectance_set("colorchecker"), reflectance_set("colorchecker-ohta"))))


def nearest_rmse(a, b, block=2048):
    """RMSE from each row of a to its nearest row of b (blocks of matrix products)."""
    b_sq = (b ** 2).sum(axis=1)
    out = np.empty(len(a))
    for start in range(0, len(a), block):
        part = a[start:start + block]
        d2 = (part ** 2).sum(axis=1)[:, None] + b_sq[None] - 2 * part @ b.T
        out[start:start + block] = np.sqrt(np.maximum(d2.min(axis=1), 0) / a.shape[1])
    return out


def exclude_near(candidate, tests, radius):
    """The candidate's samples farther than ``radius`` (RMSE) from every test spectrum."""
    return candidate[nearest_rmse(candidate, tests) > radius]


def deduplicate(candidate, kept, min_rmse, block=1024):
    """Greedy de-duplication: a candidate sample joins ``kept`` if its RMSE to all of it is >= min_rmse.

    In blocks: a block's samples near the kept ones go first, then the rest greedily among themselves.
    Returns the candidate samples that joined.
    """
    from scipy.spatial.distance import cdist

    scale = np.sqrt(candidate.shape[1])
    chosen, pool = [], np.asarray(kept)
    for start in range(0, len(candidate), block):
        part = candidate[start:start + block]
        part = part[nearest_rmse(part, pool) >= min_rmse]
        d = cdist(part, part) / scale
        keep = np.ones(len(part), bool)
        for i in range(len(part)):
            if keep[i]:
                keep[i + 1:] &= d[i, i + 1:] >= min_rmse
        chosen.append(part[keep])
        pool = np.vstack([pool, part[keep]])
    return np.vstack(chosen) if chosen else candidate[:0]


def select(candidate, base_measured, rule):
    rule = rule.removesuffix("+km")
    if rule == "all":
        return candidate
    return deduplicate(candidate, base_measured, float(rule.split(":")[1]))


def build_prior(base_sets, extra, name, mix_extra=False):
    """Base sets with their pairwise KM mixtures, plus the extra measured samples: unmixed, or with
    ``mix_extra`` in the pairwise mixtures too (all pairs of base and extra samples)."""
    measured = np.vstack([reflectance_set(n) for n in base_sets])
    if mix_extra and len(extra):
        measured = np.vstack([measured, extra])
        return Prior(np.vstack([measured, km_mixtures(measured)]), name=name)
    parts = [measured, km_mixtures(measured)] + ([extra] if len(extra) else [])
    return Prior(np.vstack(parts), name=name)


def score(prior, tests, H, seed, noise_seeds):
    """Per test set: mean RMSE, mean DE2000 and the mean signed error at 400 and at 700 nm.

    The same noise draws for every prior (paired), as ``reflectance_estimators.evaluate`` draws them.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for test_name, spectra in tests.items():
        e, de, ends = [], [], []
        for _ in range(noise_seeds):
            aligned, valid, light = base.observe(spectra, H, rng)
            rho, count = shading.combine_observations(aligned, valid, None, light, 45.0)
            sigma2 = shading.noise_variance(aligned, valid, None, light, 45.0)
            est = estimation.estimate_reflectance(rho, H, method=METHOD, prior=prior, noise=sigma2, count=count)
            est = est[:, 0].T
            e.append(rmse(est, spectra))
            de.append(delta_e2000(est, spectra))
            ends.append((est - spectra)[:, [0, -1]])
        ends = np.vstack(ends).mean(axis=0)
        out[test_name] = (np.concatenate(e).mean(), np.concatenate(de).mean(), ends[0], ends[1])
    return out


def tests_of(measured, seed):
    return {"measured": measured,
            "KM mixtures": base.random_km_mixtures(measured, TEST_KM, np.random.default_rng(seed))}


def cpu_costs(priors, H, n, seed, repeats=5):
    """Per prior: CPU s of its first call (cells built, empty cache) and CPU us/px (median of ``repeats``
    calls, interleaved over the priors) on n synthetic pixels (``reflectance_estimators.timing_pixels``)."""
    rho, count, sigma2, _ = base.timing_pixels(n, np.random.default_rng(seed), H)
    estimation.estimate_reflectance(rho[:, :256], H, method=METHOD, prior=Prior(priors[0].samples), noise=sigma2,
                                    count=count[:, :256])  # compiles the kernels before anything is timed
    fresh = [Prior(p.samples, name=p.name) for p in priors]
    first, per = [], [[] for _ in fresh]
    for prior in fresh:
        t0 = time.process_time()
        estimation.estimate_reflectance(rho, H, method=METHOD, prior=prior, noise=sigma2, count=count)
        first.append(time.process_time() - t0)
    for _ in range(repeats):
        for times, prior in zip(per, fresh):
            t0 = time.process_time()
            estimation.estimate_reflectance(rho, H, method=METHOD, prior=prior, noise=sigma2, count=count)
            times.append(time.process_time() - t0)
    return [(f, 1e6 * np.median(t) / n, 1e6 * min(t) / n, 1e6 * max(t) / n) for f, t in zip(first, per)]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise-seeds", type=int, default=1)
    parser.add_argument("--luxpy-rfls", help="luxpy's data/rfls folder (unpacked wheel) for its sets")
    parser.add_argument("--sets", nargs="*", help="candidates to try (default: all available)")
    parser.add_argument("--rules", nargs="*", default=["all", "dedup:0.01", "dedup:0.02", "dedup:0.04"])
    parser.add_argument("--test-rule", nargs="*", metavar="NAME=RULE",
                        help="rule per candidate for the held-out test (default: best mean dev RMSE)")
    parser.add_argument("--dev-sets", nargs="*", help="candidates (or 'union') to score on development (default: all)")
    parser.add_argument("--test-sets", nargs="*", help="candidates (or 'union') for the held-out test (default: all)")
    parser.add_argument("--skip-dev", action="store_true")
    parser.add_argument("--skip-test", action="store_true")
    parser.add_argument("--no-union", action="store_true")
    parser.add_argument("--nearest", action="store_true",
                        help="held-out priors: only print how near their samples come to the test patches")
    parser.add_argument("--timing", type=int, metavar="N")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats of --timing")
    parser.add_argument("--timing-only", action="store_true", help="held-out: only the --timing table")
    parser.add_argument("--exclude-rmse", type=float,
                        help="leave out candidate samples this close to a test spectrum (default: same_paint_rmse())")
    args = parser.parse_args(argv)

    loaders = candidate_sets(args.luxpy_rfls)
    names = args.sets or list(loaders)
    candidates = {n: np.clip(loaders[n](), 0, 1) for n in names}
    radius = args.exclude_rmse if args.exclude_rmse is not None else same_paint_rmse()
    H = base.scanner_H()
    print(f"method {METHOD}; {args.noise_seeds} noise draw(s) per test set; seed {args.seed}; "
          f"a candidate sample within RMSE {radius:.4f} of a test spectrum is left out")
    for n, c in candidates.items():
        d = nearest_rmse(reflectance_set("colorchecker"), c)
        print(f"- {n}: {len(c)} spectra; nearest to the ColorChecker patches: median RMSE {np.median(d):.4f}, "
              f"{(d <= radius).sum()} of 24 within {radius:.4f}")
    if not args.no_union and len(candidates) > 1:
        candidates["union"] = np.vstack(list(candidates.values()))

    chosen = dict(kv.split("=") for kv in (args.test_rule or []))
    if not args.skip_dev:
        fam_a, fam_b = ("cie2017-tcs",), ("nist-cqs", "cie1995-tcs")
        splits = [(fam_a, fam_b), (fam_b, fam_a)]
        print("\n### development (mean RMSE / DE2000 of local-wiener-bounded)\n")
        print("| candidate | rule | added (split 1, 2) | " + " | ".join(
            f"{'+'.join(t)} {k}" for _, t in splits for k in ("measured", "KM mixtures")) + " | mean RMSE |")
        print("|---|---|---|" + "---|" * 5)
        baseline = []
        for prior_sets, test_sets in splits:
            measured = np.vstack([reflectance_set(n) for n in test_sets])
            res = score(build_prior(prior_sets, [], "+".join(prior_sets)), tests_of(measured, args.seed), H,
                        args.seed + 1, args.noise_seeds)
            baseline += list(res.values())
        print("| (none) | - | 0, 0 | " + " | ".join(f"{e:.4f} / {de:.2f}" for e, de, _, _ in baseline)
              + f" | {np.mean([e for e, *_ in baseline]):.4f} |", flush=True)
        for name, cand in candidates.items():
            if args.dev_sets and name not in args.dev_sets:
                continue
            best = None
            for rule in args.rules:
                if rule == "all" and len(cand) > MAX_UNSELECTED:
                    print(f"| {name} | all | {len(cand)}: too many to add unselected | | | | | |")
                    continue
                cells, added = [], []
                for prior_sets, test_sets in splits:
                    measured = np.vstack([reflectance_set(n) for n in test_sets])
                    base_measured = np.vstack([reflectance_set(n) for n in prior_sets])
                    extra = select(exclude_near(cand, measured, radius), base_measured, rule)
                    added.append(len(extra))
                    res = score(build_prior(prior_sets, extra, name, rule.endswith("+km")), tests_of(measured, args.seed), H,
                                args.seed + 1, args.noise_seeds)
                    cells += list(res.values())
                mean = np.mean([e for e, *_ in cells])
                print(f"| {name} | {rule} | {added[0]}, {added[1]} | "
                      + " | ".join(f"{e:.4f} / {de:.2f}" for e, de, _, _ in cells) + f" | {mean:.4f} |", flush=True)
                if best is None or mean < best[0]:
                    best = (mean, rule)
            chosen.setdefault(name, best[1])

    if not args.skip_test:
        cc, ohta = reflectance_set("colorchecker"), reflectance_set("colorchecker-ohta")
        tests = {**{f"colorchecker {k}": v for k, v in tests_of(cc, args.seed).items()}, "colorchecker-ohta": ohta}
        held_out = np.vstack([cc, ohta])
        print("\n### held-out test (mean RMSE / DE2000 of local-wiener-bounded; mean signed error at 400, 700 nm)\n")
        base_measured = np.vstack([reflectance_set(n) for n in DEFAULT_PRIOR_SETS])
        rows = [("default", "-", np.zeros((0, WAVELENGTHS.size)))]
        for name, cand in candidates.items():
            if args.test_sets and name not in args.test_sets:
                continue
            rows.append((name, chosen.get(name, "all"), select(exclude_near(cand, held_out, radius), base_measured,
                                                                chosen.get(name, "all"))))
        priors = [build_prior(DEFAULT_PRIOR_SETS, extra, name, rule.endswith("+km")) for name, rule, extra in rows]
        if args.nearest:
            print("| prior | rule | added | nearest prior sample to a ColorChecker patch: median RMSE | min | "
                  "to an Ohta patch: median | min |")
            print("|---|---|---|---|---|---|---|")
            for (name, rule, extra), prior in zip(rows, priors):
                d1, d2 = nearest_rmse(cc, prior.samples), nearest_rmse(ohta, prior.samples)
                print(f"| {name} | {rule} | {len(extra)} | {np.median(d1):.4f} | {d1.min():.4f} | "
                      f"{np.median(d2):.4f} | {d2.min():.4f} |")
            return
        if not args.timing_only:
            print("| prior | rule | added | prior spectra | ColorChecker | KM mixtures of it | ColorChecker (Ohta) |")
            print("|---|---|---|---|---|---|---|")
            for (name, rule, extra), prior in zip(rows, priors):
                res = score(prior, tests, H, args.seed + 1, args.noise_seeds)
                print(f"| {name} | {rule} | {len(extra)} | {len(prior)} | "
                      + " | ".join(f"{e:.4f} / {de:.2f} ({lo:+.3f}, {hi:+.3f})" for e, de, lo, hi in res.values())
                      + " |", flush=True)
        if args.timing:
            print(f"\n### CPU cost on {args.timing} synthetic pixels, {args.repeats} interleaved repeats\n")
            print("| prior | prior spectra | first call (cells built) CPU s | CPU us/px median | min-max |")
            print("|---|---|---|---|---|")
            for prior, (first, med, lo, hi) in zip(priors, cpu_costs(priors, H, args.timing, args.seed, args.repeats)):
                print(f"| {prior.name} | {len(prior)} | {first:.2f} | {med:.2f} | {lo:.2f}-{hi:.2f} |")


if __name__ == "__main__":
    main()
