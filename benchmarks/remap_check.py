"""Is ``cv2.remap`` (float32 maps, INTER_LINEAR) a drop-in for the warp's bilinear kernel? (run by hand)

    python benchmarks/remap_check.py [--repeats 9]

On 6 planes of 512 x 512 px float32 with random values in [0, 1], one thread
(``cv2.setNumThreads(1)``, as inside a dask task), it prints:

- quantisation: whether ``cv2.remap`` rounds float32 map positions to 1/32 px, from a ramp read
  at 512 positions between two pixels (the number of distinct values it returns);
- accuracy: the largest difference from ``ndimage.map_coordinates(order=1)`` (float64 positions,
  the warp's reference) over a random sub-pixel 45-degree map, and from ``cv2.remap`` of the
  fixed-point maps (``cv2.convertMaps`` to CV_16SC2);
- chunk dependence: the largest difference between the same output pixels computed from two
  windows (origins 0 and 300 px apart), as two chunks of the warp would read them: float32 maps
  hold positions relative to their window, so their rounding differs;
- speed: seconds per call, min and median of ``--repeats``, of ``cv2.remap`` (maps made by NumPy,
  counted separately) against ``map_coordinates`` and the compiled ``bilinear_planes``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np
from scipy import ndimage

from paintscan_dask.kernels.resampling import bilinear_planes

SIDE = 512
PLANES = 6


def positions(matrix, shape):
    """Source (x, y) float64 of each output pixel for a (2, 3) matrix (output (c, r) -> input (x, y))."""
    r, c = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    return matrix[0, 0] * c + matrix[0, 1] * r + matrix[0, 2], matrix[1, 0] * c + matrix[1, 1] * r + matrix[1, 2]


def remap(planes, x, y):
    """``cv2.remap`` of each plane at float32 maps (x, y), INTER_LINEAR, edges replicated."""
    mx, my = x.astype(np.float32), y.astype(np.float32)
    return np.stack([cv2.remap(p, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for p in planes])


def reference(planes, x, y):
    return np.stack([ndimage.map_coordinates(p.astype(np.float64), [y, x], order=1, mode="nearest") for p in planes])


def timed(fn, repeats):
    fn()
    seconds = []
    for _ in range(repeats):
        start = time.process_time()
        fn()
        seconds.append(time.process_time() - start)
    return min(seconds), statistics.median(seconds)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    rng = np.random.default_rng(15)
    print(f"OpenCV {cv2.__version__}, {PLANES} planes of {SIDE} x {SIDE} px, one thread")

    ramp = np.tile(np.arange(SIDE, dtype=np.float32), (4, 1))
    x = np.full((1, SIDE), 10.0) + np.arange(SIDE) / SIDE
    got = cv2.remap(ramp, x.astype(np.float32), np.ones_like(x, np.float32), cv2.INTER_LINEAR)
    print(f"quantisation: {np.unique(got).size} distinct values from {SIDE} positions within one pixel "
          f"(1/32 px rounding would give 33); largest error {np.abs(got[0] - x[0]).max():.2e} px")

    planes = rng.random((PLANES, SIDE + 300, SIDE + 300)).astype(np.float32)
    t = np.deg2rad(45.0)
    matrix = np.array([[np.cos(t), -np.sin(t), 180.3 + rng.random()], [np.sin(t), np.cos(t), -110.7 + rng.random()]])
    x, y = positions(matrix, (SIDE, SIDE))
    expected = reference(planes, x, y)
    print(f"accuracy: largest |remap - map_coordinates| {np.abs(remap(planes, x, y) - expected).max():.2e}; "
          f"compiled bilinear {np.abs(_compiled(planes, matrix) - expected).max():.2e}")
    fixed = cv2.convertMaps(x.astype(np.float32), y.astype(np.float32), cv2.CV_16SC2)
    quantised = np.stack([cv2.remap(p, *fixed, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for p in planes])
    print(f"          fixed-point maps (CV_16SC2): {np.abs(quantised - expected).max():.2e}")

    shift = 300
    moved = remap(planes[:, shift:, shift:], x - shift, y - shift)
    inside = (x >= shift) & (y >= shift)
    print(f"chunk dependence: same pixels from windows {shift} px apart differ by up to "
          f"{np.abs(moved - remap(planes, x, y))[:, inside].max():.2e} (remap), "
          f"{np.abs(_compiled(planes[:, shift:, shift:], matrix - [[0, 0, shift], [0, 0, shift]]) - _compiled(planes, matrix))[:, inside].max():.2e} (compiled)")

    x32, y32 = x.astype(np.float32), y.astype(np.float32)
    rows = [("remap (float32 maps given)", lambda: [cv2.remap(p, x32, y32, cv2.INTER_LINEAR,
                                                              borderMode=cv2.BORDER_REPLICATE) for p in planes]),
            ("  making the float32 maps", lambda: [a.astype(np.float32) for a in positions(matrix, (SIDE, SIDE))]),
            ("map_coordinates(order=1)", lambda: reference(planes, x, y)),
            ("compiled bilinear_planes", lambda: _compiled(planes, matrix))]
    print(f"speed, CPU seconds for {PLANES} planes, min / median of {args.repeats}:")
    for name, fn in rows:
        low, mid = timed(fn, args.repeats)
        print(f"  {name:28s} {low:.4f} / {mid:.4f}  ({mid / (PLANES * SIDE * SIDE) * 1e9:.1f} ns per sample)")


def _compiled(planes, matrix):
    out = np.empty((planes.shape[0], SIDE, SIDE), np.float32)
    bilinear_planes(np.ascontiguousarray(planes), np.asarray(matrix, np.float64), np.zeros(4), out, finite=True)
    return out


if __name__ == "__main__":
    main()
