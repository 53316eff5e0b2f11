"""Write a simulated scan set (docs/scanset.md) with its ground truth, tile by tile.

Each direction is rendered one tile at a time in TIFF tile order; the geometry of
a tile (height, normals, shadows) is computed once and feeds both lamps' TIFF
writers, each a thread fed through a bounded queue. Directions render in
parallel threads (numpy releases the GIL), so memory is a few tiles per thread,
whatever the size.
"""

from __future__ import annotations

import csv
import os
import pathlib
import queue
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import tifffile
import yaml

from paintscan_dask.model.conventions import COMPONENTS, UM_PER_MM, WAVELENGTHS, band_names, compose_affines, invert_affine
from paintscan_dask.errors import PaintscanError
from paintscan_dask.simulate.scanner import WHITE_REFLECTANCE, Lamp, Scanner, placement_poses, spectral_responses
from paintscan_dask.simulate.scene import PAINTING_FRACTION, Scene

DIRECTIONS_DEG = (0, 45, 90, 135, 180, 225, 270, 315)
MIN_SIDE_PX = 128
MAX_DIRECTIONS = 99
"""Directions are noise-stream keys 0..98, beside LID_STREAM and WHITE_STREAM."""
LAMP_NAMES = ("white", "blue")
GEOMETRIES = {"same": (0.0, 0.0), "opposite": (0.0, 180.0)}
"""Lamp azimuths (white, blue) in the scanner, degrees."""

LID_NOISE = 0.004
LID_STREAM, WHITE_STREAM = 100, 200
"""Noise-stream keys beside the direction indices."""
WORKERS = min(4, os.cpu_count() or 1)
N_LASER, N_SPECTRO = 21, 20
LASER_NOISE_UM, SPECTRO_NOISE = 0.2, 0.003
SPECTRO_RADIUS_MM = 0.6


def simulate_scanset(out_dir, *, size, seed: int, geometry: str = "same", placement_deg: float = 3.0,
                     placement_mm: float = 2.0, dpi: float = 600.0, paints: str = "colorchecker",
                     directions_deg=DIRECTIONS_DEG, reference_direction: float | None = None,
                     tile: int = 512, progress=None) -> pathlib.Path:
    """Simulate a six-band scan set of a procedural painting, with ground truth.

    Parameters
    ----------
    out_dir : path
        Folder to create (or fill); it receives ``scanset.yaml`` and the files it names.
    size : int or (int, int)
        N for scans of N x N pixels, or (rows, columns); each side at least ``MIN_SIDE_PX``.
        The painting is a square of 0.62 times the shorter side, centred on the bed.
    seed : int
        Seed of every random choice (placement, painting, noise).
    geometry : {"same", "opposite"}
        Both lamps at scanner azimuth 0, or white at 0 and blue at 180 (incidence 45 degrees).
    placement_deg, placement_mm : float
        Bounds of the uniform placement error of each direction (rotation, translation).
        The translation is further limited so that the painting stays on the bed.
    dpi : float
        Scan resolution; the pixel pitch is 25.4 / dpi mm.
    paints : str
        Measured reflectance set of the paints (``spectra.REFLECTANCE_SETS``).
    directions_deg : sequence of float
        Nominal rotations of the painting, at least 3 different ones (any angles).
    reference_direction : float, optional
        The direction whose scan frame is the painting frame; default the first.
    tile : int
        TIFF tile and Zarr chunk side (a multiple of 16).
    progress : callable, optional
        ``progress(done_units, total_units)``, called as tiles finish (from worker
        threads, one call at a time); a unit is one tile of one TIFF.

    Returns
    -------
    pathlib.Path
        The scan-set folder.
    """
    if geometry not in GEOMETRIES:
        raise PaintscanError(f"unknown geometry {geometry!r}; choose one of: {', '.join(GEOMETRIES)}")
    shape = _shape(size)
    if min(shape) < MIN_SIDE_PX:
        raise PaintscanError(f"size {size} is too small; use at least {MIN_SIDE_PX} px a side")
    directions = tuple(float(d) for d in directions_deg)
    if len(set(directions)) != len(directions) or len(directions) < 3 or len(directions) > MAX_DIRECTIONS:
        raise PaintscanError(f"directions {list(directions_deg)}: give 3 to {MAX_DIRECTIONS} different angles")
    reference = directions[0] if reference_direction is None else float(reference_direction)
    if reference not in directions:
        raise PaintscanError(f"reference direction {reference_direction} is not one of {list(directions_deg)}")
    if tile < 16 or tile % 16:
        raise PaintscanError(f"tile {tile} must be a positive multiple of 16")
    if not dpi > 0 or placement_deg < 0 or placement_mm < 0:
        raise PaintscanError("dpi must be positive, placement_deg and placement_mm not negative")
    sim = _Simulation(shape=shape, seed=seed, geometry=geometry, placement_deg=placement_deg,
                      placement_mm=placement_mm, dpi=dpi, paints=paints, directions=directions,
                      reference=reference, tile=tile)
    out = pathlib.Path(out_dir)
    for sub in ("scans", "white", "calibration", "measurements"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    sim.write_calibration(out)
    sim.write_measurements(out)
    sim.write_yaml(out)
    sim.render(out, progress)
    return out


def _shape(size) -> tuple[int, int]:
    """(rows, cols) of ``size``: an int N (N x N) or a pair."""
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        return int(size), int(size)
    try:
        rows, cols = (int(n) for n in size)
    except (TypeError, ValueError):
        raise PaintscanError(f"size {size!r}: give N or (rows, columns)") from None
    return rows, cols


def _direction_name(direction: float):
    """A direction as the scan-set template's ``{direction:03d}`` expects it (whole degrees as int)."""
    return int(direction) if float(direction).is_integer() else direction


class _Simulation:
    """The simulated scene, scanner and poses, and the writing of every file."""

    def __init__(self, *, shape, seed, geometry, placement_deg, placement_mm, dpi, paints, directions, reference,
                 tile):
        self.shape, self.seed, self.geometry, self.dpi, self.tile = shape, seed, geometry, dpi, tile
        self.directions, self.reference = directions, reference
        self.pitch = 25.4 / dpi
        self.rng = np.random.default_rng(seed)
        # the painting's half-diagonal at 45 degrees, plus a rotation error, must fit on the bed
        side = min(shape)
        margin = side / 2 - PAINTING_FRACTION * side / 2 * np.sqrt(2) - 2
        self.theta, self.poses = placement_poses(self.rng, directions, shape=shape, pitch_mm=self.pitch,
                                                 placement_deg=placement_deg, placement_mm=placement_mm,
                                                 margin_px=max(margin, 0.0))
        self.placement = {"placement_deg": placement_deg, "placement_mm": placement_mm}
        self.scene = Scene(self.rng, shape=shape, pitch_mm=self.pitch, paints=paints)
        lamps = [Lamp(name, az, shape=shape, falloff_x=fx, drift_y=dy)
                 for name, az, fx, dy in zip(LAMP_NAMES, GEOMETRIES[geometry], (0.18, 0.22), (0.02, -0.03))]
        self.scanner = Scanner(lamps, self.scene.palette, pitch_mm=self.pitch)
        self.ref = directions.index(reference)
        whole = all(float(d).is_integer() for d in directions)
        self.scan_template = "scans/d{direction:03d}_{lamp}.tif" if whole else "scans/d{direction}_{lamp}.tif"
        to_ref_canvas = invert_affine(self.poses[self.ref])
        self.truth_affine = np.stack([compose_affines(p, to_ref_canvas) for p in self.poses])
        self.rotation = self.theta - self.theta[self.ref]
        rise = self.pitch * UM_PER_MM / np.tan(np.deg2rad(lamps[0].incidence_deg))
        self.halo = int(np.ceil(self.scene.max_relief_um / rise)) + 2

    # ---- small files -------------------------------------------------------------------
    def write_calibration(self, out):
        rows = np.column_stack([WAVELENGTHS, spectral_responses().T])
        _write_csv(out / "calibration/responses.csv", ["wavelength_nm"] + band_names(LAMP_NAMES), rows)

    def write_measurements(self, out):
        laser = self._laser_points()
        _write_csv(out / "measurements/laser.csv", ["x_mm", "y_mm", "height_um"], laser)
        spectro = self._spectro_points()
        header = ["x_mm", "y_mm"] + [str(int(w)) for w in WAVELENGTHS]
        _write_csv(out / "measurements/spectro.csv", header, spectro)

    def write_yaml(self, out):
        lamps = {lamp.name: {"azimuth_deg": lamp.azimuth_deg, "incidence_deg": lamp.incidence_deg}
                 for lamp in self.scanner.lamps}
        doc = {
            "painting": f"sim-seed{self.seed}",
            "dpi": float(self.dpi),
            "directions_deg": [_direction_name(d) for d in self.directions],
            "reference_direction": _direction_name(self.reference),
            "lamps": lamps,
            "scans": self.scan_template,
            "white": "white/{lamp}.tif",
            "white_reflectance": WHITE_REFLECTANCE,
            "responses": "calibration/responses.csv",
            "laser_heights": "measurements/laser.csv",
            "spectro_points": "measurements/spectro.csv",
            "spectro_radius_mm": round(self.spectro_radius_px * self.pitch, 4),
            "truth": "truth.zarr",
        }
        (out / "scanset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))

    # ---- sampling the truth on the reference grid ----------------------------------------
    def _grid_to_canvas(self, j, c0, r0):
        """Affine: grid pixel (c, r) of scan j, starting at scan pixel (c0, r0) -> canvas mm."""
        grid = np.array([[1.0, 0.0, c0], [0.0, 1.0, r0]])
        return self.pitch * compose_affines(invert_affine(self.poses[j]), grid)

    def _ref_points(self, uv):
        """Reference-scan pixel (c, r) of painting points at fractions ``uv`` (n, 2) of its side."""
        canvas_px = (self.scene.origin_mm + uv * self.scene.side_mm) / self.pitch
        return canvas_px @ self.poses[self.ref][:, :2].T + self.poses[self.ref][:, 2]

    def _laser_points(self):
        # a 5 x 5 grid less its corners, jittered, inside the inner 76 % of the painting
        g = np.linspace(0.12, 0.88, 5)
        grid = [(g[i], g[k]) for i in range(5) for k in range(5) if not (i in (0, 4) and k in (0, 4))]
        rows = []
        for c, r in self._ref_points(np.array(grid) + self.rng.uniform(-0.04, 0.04, (N_LASER, 2))):
            c0, r0 = int(np.floor(c)), int(np.floor(r))
            h, _ = self.scene.sample(self._grid_to_canvas(self.ref, c0, r0), (2, 2))
            fc, fr = c - c0, r - r0
            z = (h[0, 0] * (1 - fc) * (1 - fr) + h[0, 1] * fc * (1 - fr)
                 + h[1, 0] * (1 - fc) * fr + h[1, 1] * fc * fr)
            rows.append([c * self.pitch, r * self.pitch, z + self.rng.normal(0, LASER_NOISE_UM)])
        return np.array(rows)

    @property
    def spectro_radius_px(self) -> int:
        """Radius of the spectrophotometer's spot: SPECTRO_RADIUS_MM, less on small paintings."""
        return max(1, int(round(min(SPECTRO_RADIUS_MM, self.scene.side_mm / 60) / self.pitch)))

    def _spectro_points(self):
        """Points whose spot (``spectro_radius_px``) holds one paint."""
        radius = self.spectro_radius_px
        yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
        disc = xx**2 + yy**2 <= radius**2
        found, used = [], set()
        for attempt, (c, r) in enumerate(self._ref_points(self.rng.uniform(0.06, 0.94, (800, 2)))):
            c, r = int(round(c)), int(round(r))
            _, paint = self.scene.sample(self._grid_to_canvas(self.ref, c - radius, r - radius), disc.shape)
            p = int(paint[radius, radius])
            if np.all(paint[disc] == p) and (p not in used or attempt >= 400):
                used.add(p)
                found.append([c * self.pitch, r * self.pitch]
                             + list(self.scene.palette[p] + self.rng.normal(0, SPECTRO_NOISE, len(WAVELENGTHS))))
                if len(found) == N_SPECTRO:
                    return np.array(found)
        raise PaintscanError(f"found only {len(found)} uniform paint areas for spectro points; use a larger size")

    # ---- rendering --------------------------------------------------------------------
    def _tiles(self):
        t, (rows, cols) = self.tile, self.shape
        return [(r0, min(r0 + t, rows), c0, min(c0 + t, cols)) for r0 in range(0, rows, t) for c0 in range(0, cols, t)]

    def _rng(self, *key):
        """The noise generator of one tile of one file: any tile can be rendered alone, in any order."""
        return np.random.default_rng([self.seed, *key])

    def render_tile(self, j, r0, r1, c0, c1):
        """Both lamps' scans of one tile of direction j, with its truth masks and geometry.

        Returns ``images`` (per lamp, (rows, cols, 3) uint16), ``masks`` (per lamp, dict of
        shadow/highlight/saturated), ``height`` (um), ``normal`` (3, rows, cols), ``paint``.
        """
        h = self.halo
        shape = (r1 - r0 + 2 * h, c1 - c0 + 2 * h)
        height, paint = self.scene.sample(self._grid_to_canvas(j, c0 - h, r0 - h), shape)
        normal, lit = self.scanner.geometry(height, h, self.scene.max_relief_um)
        paint = paint[h:-h, h:-h]
        hs = self.scanner.hs[paint]
        # the grey lid has a faint texture of its own, fixed in the scanner
        lid = paint == 0
        texture = 1 + LID_NOISE * self._rng(LID_STREAM, r0, c0).standard_normal(lid.shape)
        hs[lid] *= texture[lid][:, None]
        images, masks = [], []
        for k, lamp in enumerate(self.scanner.lamps):
            shade, spec, shadow = lit[lamp.azimuth_deg]
            counts, highlight = self.scanner.signal(k, hs, shade, spec, lamp.profile(r0, r1, c0, c1))
            image = self.scanner.expose(counts, self._rng(j, k, r0, c0))
            images.append(image)
            masks.append({"shadow": shadow, "highlight": highlight.any(axis=-1),
                          "saturated": (image == np.iinfo(np.uint16).max).any(axis=-1)})
        return images, masks, height[h:-h, h:-h], normal, paint

    def render(self, out, progress):
        """Render every scan, the white scans and the truth; report progress per tile."""
        tiles = self._tiles()
        n_lamps = len(self.scanner.lamps)
        total = (len(self.directions) + 1) * n_lamps * len(tiles)
        truth = self._truth_template(out / "truth.zarr")
        done = [0]
        lock = threading.Lock()

        def advance(units):
            with lock:
                done[0] += units
                if progress is not None:
                    progress(done[0], total)

        def direction(j):
            name = _direction_name(self.directions[j])
            paths = [out / self.scan_template.format(direction=name, lamp=lamp.name) for lamp in self.scanner.lamps]
            with _TiffSinks(paths, self.shape, self.tile, self.dpi) as sinks:
                for r0, r1, c0, c1 in tiles:
                    images, masks, height, normal, paint = self.render_tile(j, r0, r1, c0, c1)
                    sinks.put(images)
                    for k, mask in enumerate(masks):
                        for name, value in mask.items():
                            truth[name][j, k, r0:r1, c0:c1] = value
                    if j == self.ref:
                        truth["height"][r0:r1, c0:c1] = height.astype(np.float32)
                        truth["normal"][:, r0:r1, c0:c1] = normal.astype(np.float32)
                        truth["paint"][r0:r1, c0:c1] = paint
                    advance(n_lamps)

        def white():
            paths = [out / f"white/{lamp.name}.tif" for lamp in self.scanner.lamps]
            with _TiffSinks(paths, self.shape, self.tile, self.dpi) as sinks:
                for r0, r1, c0, c1 in tiles:
                    sinks.put([self.scanner.expose(self.scanner.white(k, lamp.profile(r0, r1, c0, c1)),
                                                   self._rng(WHITE_STREAM, k, r0, c0))
                               for k, lamp in enumerate(self.scanner.lamps)])
                    advance(n_lamps)

        with ThreadPoolExecutor(max_workers=WORKERS) as pool:
            jobs = [pool.submit(direction, j) for j in range(len(self.directions))] + [pool.submit(white)]
            for job in jobs:
                job.result()
        _finish_truth(out / "truth.zarr")

    def _truth_template(self, path):
        """Create truth.zarr (metadata and the small variables); return its zarr group."""
        import dask.array as da
        import xarray as xr
        import zarr

        (rows, cols), t = self.shape, self.tile
        n_dir, n_lamp = len(self.directions), len(LAMP_NAMES)
        coords = {
            "y": ("y", np.arange(rows) * self.pitch, {"units": "mm", "long_name": "painting-frame y (row * pitch)"}),
            "x": ("x", np.arange(cols) * self.pitch, {"units": "mm", "long_name": "painting-frame x (column * pitch)"}),
            "direction": ("direction", np.array(self.directions, float), {"units": "degree",
                                                                          "long_name": "nominal rotation"}),
            "lamp": ("lamp", _strings(LAMP_NAMES), {"long_name": "lamp"}),
            "component": ("component", _strings(COMPONENTS), {"long_name": "normal component"}),
            "wavelength": ("wavelength", WAVELENGTHS, {"units": "nm", "long_name": "wavelength"}),
            "band": ("band", _strings(band_names(LAMP_NAMES)), {"long_name": "scanner band (lamp_channel)"}),
            # the dimension cannot be called "paint": that name is the paint map
            "paint_id": ("paint_id", np.arange(len(self.scene.palette)), {"long_name": "paint index (0 = bed lid)"}),
            "paint_label": ("paint_id", _strings(self.scene.labels),
                            {"long_name": "paint: measured sample or KM mixture"}),
        }

        tiled = {  # name: dims, shape, chunk, dtype, attrs; written tile by tile later
            "height": (("y", "x"), (rows, cols), (t, t), np.float32, {"units": "um", "long_name": "surface height"}),
            "normal": (("component", "y", "x"), (3, rows, cols), (3, t, t), np.float32,
                       {"units": "1", "long_name": "unit surface normal"}),
            "paint": (("y", "x"), (rows, cols), (t, t), np.uint16,
                      {"units": "1", "long_name": "index of the topmost paint"}),
        }
        for name, text in (("shadow", "cast or attached shadow, scanner frame of each scan"),
                           ("highlight", "specular above 5 % of diffuse, scanner frame of each scan"),
                           ("saturated", "a channel at 65535, scanner frame of each scan")):
            tiled[name] = (("direction", "lamp", "row", "col"), (n_dir, n_lamp, rows, cols), (1, 1, t, t), bool,
                           {"units": "1", "long_name": text})
        # one dask chunk per template: it is never computed, so its graph stays one task at any size
        data = {name: (dims, da.zeros(shape, chunks=-1, dtype=dtype), attrs)
                for name, (dims, shape, _, dtype, attrs) in tiled.items()}
        data.update({
            "paint_reflectance": (("paint_id", "wavelength"), self.scene.palette.astype(np.float32),
                                  {"units": "1", "long_name": "paint spectral reflectance factor"}),
            "affine": (("direction", "affine_row", "affine_col"), self.truth_affine,
                       {"units": "px", "long_name": "true map reference pixel (c, r, 1) -> scan pixel (c, r)"}),
            "rotation_deg": (("direction",), self.rotation,
                             {"units": "degree", "long_name": "true rotation relative to the reference"}),
            "responses": (("band", "wavelength"), spectral_responses(),
                          {"units": "1", "long_name": "band response H_i(lambda) = lamp x camera (no 5 nm step)"}),
        })
        ds = xr.Dataset({k: xr.Variable(*v) for k, v in data.items()}, coords=coords)
        ds.attrs.update({"seed": self.seed, "geometry": self.geometry, "dpi": self.dpi, "pixel_pitch_mm": self.pitch,
                         "reference_direction": self.reference, "complete": False, **self.placement,
                         "pose_rotation_deg": self.theta.tolist()})
        encoding = {name: {"chunks": spec[2]} for name, spec in tiled.items()}
        ds.to_zarr(path, mode="w", compute=False, zarr_format=3, consolidated=False, encoding=encoding)
        return zarr.open_group(path, mode="r+")


def _finish_truth(path):
    """Mark the truth store complete (unwritten chunks would read as fill values) and consolidate it."""
    import zarr

    group = zarr.open_group(path, mode="r+")
    group.attrs["complete"] = True
    with warnings.catch_warnings():  # consolidated metadata is a zarr-python extension on v3: harmless here
        warnings.simplefilter("ignore", zarr.errors.ZarrUserWarning)
        zarr.consolidate_metadata(path)


class _TiffSinks:
    """One tiled RGB TIFF writer thread per path, fed tile by tile through bounded queues."""

    def __init__(self, paths, shape, tile, dpi):
        self.shape, self.tile = shape, tile
        self.queues = [queue.Queue(maxsize=4) for _ in paths]
        self.errors = []
        self.threads = [threading.Thread(target=self._write, args=(p, q, dpi), daemon=True)
                        for p, q in zip(paths, self.queues)]

    def __enter__(self):
        for thread in self.threads:
            thread.start()
        return self

    def put(self, images):
        """Queue one tile per file (tiles arrive in row-major TIFF order)."""
        for q, image in zip(self.queues, images):
            padded = np.zeros((self.tile, self.tile, 3), np.uint16)
            padded[:image.shape[0], :image.shape[1]] = image
            q.put(padded)  # never blocks for ever: a failed writer drains its queue
        if self.errors:
            raise self.errors[0]

    def _write(self, path, q, dpi):
        def tiles():
            while (item := q.get()) is not None:
                yield item

        try:
            big = self.shape[0] * self.shape[1] * 6 > 2**31
            with tifffile.TiffWriter(path, bigtiff=big) as tif:
                tif.write(tiles(), shape=(*self.shape, 3), dtype=np.uint16, tile=(self.tile, self.tile),
                          photometric="rgb", planarconfig="contig", compression=None,
                          resolution=(dpi, dpi), resolutionunit="INCH", metadata=None)
        except BaseException as exc:  # reported to the renderer by put() and __exit__
            self.errors.append(exc)
            while q.get() is not None:  # drain, so the renderer never blocks
                pass

    def __exit__(self, exc_type, exc, tb):
        for q in self.queues:
            q.put(None)
        for thread in self.threads:
            thread.join()
        if self.errors and exc is None:
            raise self.errors[0]
        return False


def _strings(values):
    """Strings as an object array: Zarr v3 stores them as variable-length UTF-8."""
    return np.array(list(values), dtype=object)


def _write_csv(path, header, rows):
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows([[f"{v:.6g}" for v in row] for row in rows])

