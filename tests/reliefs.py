"""A procedural painting relief for the height tests and benchmarks (a test fixture, not package code)."""

from __future__ import annotations

import numpy as np


def synthetic_relief(shape, *, pitch_mm: float, seed: int = 0, n_strokes: int = 80) -> np.ndarray:
    """A procedural painting relief (um) for tests and benchmarks: sag + tilt + impasto strokes.

    A low-frequency canvas sag (~250 um) and tilt, and elongated strokes
    with ridges across them (up to ~200 um, walls a few px wide): several
    hundred um of relief, smooth enough that central differences give its
    exact normals. Deterministic in ``seed``.
    """
    rng = np.random.default_rng(seed)
    rows, cols = shape
    y = (np.arange(rows)[:, None] + 0.0) / max(rows, cols)
    x = (np.arange(cols)[None, :] + 0.0) / max(rows, cols)
    z = 250.0 * np.sin(np.pi * x) * np.sin(np.pi * y) + 60.0 * x - 30.0 * y
    scale_px = max(rows, cols)
    for _ in range(n_strokes):
        cx, cy = rng.uniform(0, 1, 2) * [cols / scale_px, rows / scale_px]
        angle = rng.uniform(0, np.pi)
        length = rng.uniform(0.03, 0.15)
        width = max(rng.uniform(0.004, 0.015), 6.0 / scale_px)
        amp = rng.uniform(30, 200)
        ridges = rng.integers(2, 6)
        reach = 0.75 * length + 2.5 * width  # beyond it the stroke is < 1e-6 of its height
        r0, r1 = (max(0, int((cy - reach) * scale_px)), min(rows, int((cy + reach) * scale_px) + 1))
        c0, c1 = (max(0, int((cx - reach) * scale_px)), min(cols, int((cx + reach) * scale_px) + 1))
        if r0 >= r1 or c0 >= c1:
            continue
        xs, ys = x[:, c0:c1], y[r0:r1]
        u = (xs - cx) * np.cos(angle) + (ys - cy) * np.sin(angle)
        v = -(xs - cx) * np.sin(angle) + (ys - cy) * np.cos(angle)
        body = np.exp(-0.5 * (u / (length / 2)) ** 8) * np.exp(-0.5 * (v / width) ** 4)
        ridge = 1.0 - 0.3 * (0.5 - 0.5 * np.cos(np.pi * ridges * v / width))
        z[r0:r1, c0:c1] += amp * body * ridge
    return z
