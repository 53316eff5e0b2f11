"""The simulated painting: a procedural relief and paint map, evaluable on any grid.

The painting lives in the *canvas frame* (mm, x right, y down), a square of side
``0.62 N`` pixels centred on the scanner bed; around it is the bed's grey lid.
Everything is a deterministic function of canvas coordinates, so any tile of any
scan can be rendered on its own, in any order.

Relief (um, positive toward the sensor) = canvas sag + canvas weave (damped
under paint) + a thin underpainting + impasto strokes. Paint = the last stroke
covering a point, else the underpainting cell, else the lid (index 0).
"""

from __future__ import annotations

import numpy as np

from paintscan_dask.model.spectra import reflectance_set

PAINTING_FRACTION = 0.62
"""Side of the painting as a fraction of the scan side (it must fit at 45 degrees)."""

LID_REFLECTANCE = 0.25
WALL_MM = 0.08
"""Width over which a stroke's edge rises to full thickness.

Walls of 60-78 degrees, so that the scanner's 45-degree light casts shadows.
"""

THICKNESS_CAP_UM = 350.0
"""Stacked strokes saturate softly toward this paint thickness (tanh)."""

WEAVE_DAMPING_UM = 60.0
"""Paint fills the canvas weave: its relief decays as exp(-thickness / this)."""
UNDERPAINT_UM = 15.0
POLYLINE_SEGMENTS = 8
BINS = 8


def km_mix(r_a, r_b, c):
    """Kubelka-Munk mixture of two opaque paints, concentration ``c`` of ``a``.

    Single-constant KM: K/S = (1 - R)^2 / (2 R) mixes linearly in concentration,
    and R = 1 + K/S - sqrt((K/S)^2 + 2 K/S).
    """
    def k_over_s(r):
        r = np.clip(r, 0.005, 0.995)
        return (1.0 - r) ** 2 / (2.0 * r)

    ks = c * k_over_s(r_a) + (1.0 - c) * k_over_s(r_b)
    return 1.0 + ks - np.sqrt(ks**2 + 2.0 * ks)


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


class Scene:
    """A seeded procedural painting on the canvas frame.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of every random choice (consumed in a fixed order).
    shape : (int, int)
        Rows and columns of the scans; the painting is a square ``0.62 min(shape)`` pixels wide,
        centred on the bed.
    pitch_mm : float
        Pixel pitch of the scans (mm).
    paints : str
        Name of a measured set in ``spectra.REFLECTANCE_SETS``.
    n_strokes : int
        Number of impasto strokes.

    Attributes
    ----------
    palette : ndarray (P, 61)
        Reflectances; 0 is the lid, then the measured set, then KM mixtures.
    labels : list of str
        A name per palette entry.
    max_relief_um : float
        Upper bound of the height anywhere (bounds the shadow ray march).
    """

    def __init__(self, rng, *, shape, pitch_mm, paints="colorchecker", n_strokes=150):
        self.pitch_mm = float(pitch_mm)
        rows, cols = shape
        self.side_mm = PAINTING_FRACTION * min(rows, cols) * pitch_mm
        centre_xy = (np.array([cols, rows], dtype=np.float64) - 1) / 2.0 * pitch_mm
        self.origin_mm = centre_xy - self.side_mm / 2.0
        self._palette(rng, paints)
        n_paint = len(self.palette)

        # canvas: weave along the painting's edges, low-frequency sag
        self.weave_period_mm = rng.uniform(0.4, 0.6, 2)
        self.weave_amp_um = rng.uniform(15.0, 30.0)
        self.sag_amp_um = rng.uniform(100.0, 300.0)
        self.sag_wave = rng.uniform(-1.5, 1.5, 2)
        self.sag_phase = rng.uniform(0.0, 2 * np.pi)

        # underpainting: flat Voronoi cells, a fixed number whatever the size
        n_cells = 14
        self.cell_seeds = rng.uniform(0.0, 1.0, (n_cells, 2)) * self.side_mm + self.origin_mm
        self.cell_paint = rng.integers(1, n_paint, n_cells)

        self._strokes(rng, n_strokes, n_paint)
        self.max_relief_um = self.sag_amp_um + 2.0 * self.weave_amp_um + UNDERPAINT_UM + THICKNESS_CAP_UM

    def _palette(self, rng, paints):
        measured = reflectance_set(paints)
        n = len(measured)
        n_mix = max(4, n // 2)
        pairs = [rng.choice(n, 2, replace=False) for _ in range(n_mix)]
        conc = rng.uniform(0.25, 0.75, n_mix)
        mixes = np.array([km_mix(measured[a], measured[b], c) for (a, b), c in zip(pairs, conc)])
        lid = np.full((1, measured.shape[1]), LID_REFLECTANCE)
        self.palette = np.vstack([lid, measured, mixes])
        self.labels = (["lid"] + [f"{paints}:{i}" for i in range(n)]
                       + [f"km:{a}+{b}@{c:.2f}" for (a, b), c in zip(pairs, conc)])

    def _strokes(self, rng, n, n_paint):
        side = self.side_mm
        centre = rng.uniform(0.03, 0.97, (n, 2)) * side + self.origin_mm
        angle = rng.uniform(0.0, np.pi, n)
        length = rng.uniform(0.08, 0.3, n) * side
        self.half_width_mm = np.maximum(rng.uniform(0.012, 0.035, n) * side, 0.15)
        bend = rng.uniform(-0.3, 0.3, n) * length
        self.amp_um = rng.uniform(0.2, 1.0, n) ** 0.7 * 250.0
        self.ridges = rng.integers(2, 7, n)
        self.ridge_depth = rng.uniform(0.2, 0.45, n)
        self.ridge_phase = rng.uniform(0.0, 2 * np.pi, n)
        self.stroke_paint = rng.integers(1, n_paint, n)

        along = np.stack([np.cos(angle), np.sin(angle)], axis=1)
        across = np.stack([-along[:, 1], along[:, 0]], axis=1)
        p0 = centre - along * length[:, None] / 2
        p2 = centre + along * length[:, None] / 2
        p1 = centre + across * bend[:, None]
        t = np.linspace(0.0, 1.0, POLYLINE_SEGMENTS + 1)[None, :, None]
        self.polylines = (1 - t) ** 2 * p0[:, None] + 2 * (1 - t) * t * p1[:, None] + t**2 * p2[:, None]
        seg = np.linalg.norm(np.diff(self.polylines, axis=1), axis=2)
        self.arc_mm = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, axis=1)], axis=1)

        # spatial bins over the painting: the strokes whose box (+ width) meets each bin
        lo = self.polylines.min(axis=1) - self.half_width_mm[:, None]
        hi = self.polylines.max(axis=1) + self.half_width_mm[:, None]
        self._box = np.concatenate([lo, hi], axis=1)
        b_lo = np.clip(((lo - self.origin_mm) / side * BINS).astype(int), 0, BINS - 1)
        b_hi = np.clip(((hi - self.origin_mm) / side * BINS).astype(int), 0, BINS - 1)
        self._bins = [[[] for _ in range(BINS)] for _ in range(BINS)]
        for k in range(n):
            for by in range(b_lo[k, 1], b_hi[k, 1] + 1):
                for bx in range(b_lo[k, 0], b_hi[k, 0] + 1):
                    self._bins[by][bx].append(k)

    def _strokes_near(self, lo, hi):
        """Indices (layer order) of strokes whose boxes meet the canvas box [lo, hi]."""
        b_lo = np.floor((lo - self.origin_mm) / self.side_mm * BINS).astype(int)
        b_hi = np.floor((hi - self.origin_mm) / self.side_mm * BINS).astype(int)
        if np.any(b_hi < 0) or np.any(b_lo >= BINS):
            return np.array([], dtype=int)
        b_lo, b_hi = np.clip(b_lo, 0, BINS - 1), np.clip(b_hi, 0, BINS - 1)
        found = {k for by in range(b_lo[1], b_hi[1] + 1) for bx in range(b_lo[0], b_hi[0] + 1)
                 for k in self._bins[by][bx]}
        ks = np.array(sorted(found), dtype=int)
        if len(ks):
            box = self._box[ks]
            meets = (box[:, 0] <= hi[0]) & (box[:, 2] >= lo[0]) & (box[:, 1] <= hi[1]) & (box[:, 3] >= lo[1])
            ks = ks[meets]
        return ks

    def sample(self, grid_to_canvas, shape):
        """Height and top paint on a regular grid.

        Parameters
        ----------
        grid_to_canvas : array_like (2, 3)
            Similarity transform mapping grid pixel (c, r, 1) to canvas mm (x, y).
        shape : tuple of int
            (rows, cols) of the grid.

        Returns
        -------
        height : ndarray (rows, cols) float64
            Surface height in um.
        paint : ndarray (rows, cols) uint16
            Index into ``palette`` of the topmost paint.
        """
        a = np.asarray(grid_to_canvas, dtype=np.float64)
        rows, cols = shape
        r = np.arange(rows, dtype=np.float64)[:, None]
        c = np.arange(cols, dtype=np.float64)[None, :]
        x = a[0, 0] * c + a[0, 1] * r + a[0, 2]
        y = a[1, 0] * c + a[1, 1] * r + a[1, 2]
        u = (x - self.origin_mm[0]) / self.side_mm
        v = (y - self.origin_mm[1]) / self.side_mm
        inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)

        paint = np.zeros(shape, dtype=np.uint16)
        nearest = np.full(shape, np.inf)
        for (sx, sy), cell_paint in zip(self.cell_seeds, self.cell_paint):
            d2 = (x - sx) ** 2 + (y - sy) ** 2
            closer = inside & (d2 < nearest)
            nearest[closer], paint[closer] = d2[closer], cell_paint
        thickness = self._add_strokes(a, shape, x, y, inside, paint)

        px, py = self.weave_period_mm
        weave = 0.5 * self.weave_amp_um * (np.cos(2 * np.pi * x / px) + np.cos(2 * np.pi * y / py))
        uc, vc = np.clip(u, 0, 1), np.clip(v, 0, 1)
        ku, kv = self.sag_wave
        sag = self.sag_amp_um * (0.6 * np.sin(np.pi * uc) * np.sin(np.pi * vc)
                                 + 0.2 * (1 + np.cos(2 * np.pi * (ku * uc + kv * vc) + self.sag_phase)))
        paint_um = UNDERPAINT_UM + THICKNESS_CAP_UM * np.tanh(thickness / THICKNESS_CAP_UM)
        height = sag + weave * np.exp(-paint_um / WEAVE_DAMPING_UM) + paint_um
        return np.where(inside, height, 0.0), paint

    def _add_strokes(self, a, shape, x, y, inside, paint):
        """Sum the strokes' thickness (um) on the grid; paint the covered pixels in layer order."""
        rows, cols = shape
        thickness = np.zeros(shape)
        corners = np.array([[x[0, 0], y[0, 0]], [x[0, -1], y[0, -1]], [x[-1, 0], y[-1, 0]], [x[-1, -1], y[-1, -1]]])
        strokes = self._strokes_near(corners.min(axis=0), corners.max(axis=0))
        if not len(strokes):
            return thickness
        mm_per_px = np.sqrt(abs(np.linalg.det(a[:, :2])))
        lin_inv = np.linalg.inv(a[:, :2])
        for k in strokes:
            pts = (self.polylines[k] - a[:, 2]) @ lin_inv.T  # grid (c, r)
            w = self.half_width_mm[k] / mm_per_px
            c0, r0 = np.maximum(np.floor(pts.min(axis=0) - w).astype(int), 0)
            c1, r1 = np.minimum(np.ceil(pts.max(axis=0) + w).astype(int) + 1, [cols, rows])
            if c0 >= c1 or r0 >= r1:
                continue
            dist, along, signed = self._nearest(pts, k, w, mm_per_px, r0, r1, c0, c1)
            edge_mm = self.half_width_mm[k] - dist * mm_per_px
            cover = (edge_mm > 0) & inside[r0:r1, c0:c1]
            if not cover.any():
                continue
            ridge = 1 - self.ridge_depth[k] * 0.5 * (1 - np.cos(np.pi * self.ridges[k] * signed / w
                                                                + self.ridge_phase[k]))
            load = 1 - 0.5 * along / self.arc_mm[k, -1]
            t = self.amp_um[k] * _smoothstep(edge_mm / WALL_MM) * ridge * load
            thickness[r0:r1, c0:c1] += np.where(cover, t, 0.0)
            paint[r0:r1, c0:c1][cover] = self.stroke_paint[k]
        return thickness

    def _nearest(self, pts, k, w, mm_per_px, r0, r1, c0, c1):
        """Distance (px), arc length (mm) and signed across-distance (px) to stroke k's polyline."""
        shape = (r1 - r0, c1 - c0)
        best = np.full(shape, (w + 2.0) ** 2)  # beyond the stroke: untouched pixels stay uncovered
        along = np.zeros(shape)
        side = np.ones(shape)
        for i in range(POLYLINE_SEGMENTS):
            p, q = pts[i], pts[i + 1]
            sc0 = max(int(np.floor(min(p[0], q[0]) - w)), c0)
            sc1 = min(int(np.ceil(max(p[0], q[0]) + w)) + 1, c1)
            sr0 = max(int(np.floor(min(p[1], q[1]) - w)), r0)
            sr1 = min(int(np.ceil(max(p[1], q[1]) + w)) + 1, r1)
            if sc0 >= sc1 or sr0 >= sr1:
                continue
            d = q - p
            len2 = max(d @ d, 1e-12)
            qx = np.arange(sc0, sc1, dtype=np.float64)[None, :] - p[0]
            qy = np.arange(sr0, sr1, dtype=np.float64)[:, None] - p[1]
            t = np.clip((qx * d[0] + qy * d[1]) / len2, 0.0, 1.0)
            d2 = (qx - t * d[0]) ** 2 + (qy - t * d[1]) ** 2
            sub = (slice(sr0 - r0, sr1 - r0), slice(sc0 - c0, sc1 - c0))
            better = d2 < best[sub]
            best[sub] = np.where(better, d2, best[sub])
            arc = self.arc_mm[k, i] + t * np.sqrt(len2) * mm_per_px
            along[sub] = np.where(better, arc, along[sub])
            cross = np.sign(d[0] * qy - d[1] * qx)
            side[sub] = np.where(better, cross, side[sub])
        dist = np.sqrt(best)
        return dist, along, side * dist
