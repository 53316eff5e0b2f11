"""Scans of test charts: a slanted edge (ISO 12233) and a checkerboard, through known optics.

Both charts are scanned the way ``scanner.Scanner`` scans a painting: reflectance times a gain that
makes the white paper (0.9) read 50000 DN, then shot noise, read noise and 16-bit quantisation
(``Scanner.expose``). The optics are a Gaussian point spread function of ``sigma_px`` and the pixel's
square aperture, so the system's MTF along the normal of an edge at angle theta to the columns is known
(``analytic_mtf``). The checkerboard may go through a radial (Brown) lens distortion, to stand for a
camera; the corners' true positions are then known (``distort``). Every pixel is a pure function of
its position, so the charts render tile by tile: memory is one tile (``TILE`` px a side, times
``SUPERSAMPLING``^2 samples for the checkerboard), whatever the size.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import tifffile
from scipy import optimize, special

from paintscan_dask.errors import PaintscanError
from paintscan_dask.simulate.scanner import WHITE_DN, WHITE_REFLECTANCE, Scanner
from paintscan_dask.system.distortion import CORNERS

EDGE_ANGLE_DEG = 5.0
"""ISO 12233:2017 asks for an edge a few degrees off the pixel columns; 5 degrees is its usual choice."""
EDGE_DARK, EDGE_LIGHT = 0.2, 0.8
"""Reflectance factors on either side of the edge: the 4:1 low-contrast edge of ISO 12233:2017."""
BOARD_DARK, BOARD_LIGHT = 0.05, 0.85
"""Reflectance factors of a printed checkerboard's black and white squares."""
SUPERSAMPLING = 4
"""Checkerboard samples per pixel side: the square aperture as a 4 x 4 mean."""
TILE = 512
EDGE_STREAM, BOARD_STREAM = 300, 301
"""Noise-stream keys of the two charts (the scan set's streams are 0..200)."""


def analytic_mtf(freq_cy_px, *, sigma_px: float, angle_deg: float = EDGE_ANGLE_DEG):
    """The simulated system's MTF along the normal of an edge at ``angle_deg`` to the columns.

    ``MTF(f) = exp(-2 pi^2 sigma^2 f^2) |sinc(f cos theta) sinc(f sin theta)|``, f in cycles per
    pixel along the edge normal, ``sinc(x) = sin(pi x) / (pi x)``: the Gaussian PSF times the unit
    square pixel aperture, whose 2-D transform taken along the normal is the product of the two sincs
    (projection-slice theorem).
    """
    f = np.asarray(freq_cy_px, dtype=np.float64)
    t = np.deg2rad(angle_deg)
    return np.exp(-2 * np.pi**2 * sigma_px**2 * f**2) * np.abs(np.sinc(f * np.cos(t)) * np.sinc(f * np.sin(t)))


def analytic_mtf_crossing(level: float, *, sigma_px: float, angle_deg: float = EDGE_ANGLE_DEG) -> float:
    """The frequency (cycles/px) where ``analytic_mtf`` first falls to ``level`` (0.5: MTF50)."""
    return optimize.brentq(lambda f: analytic_mtf(f, sigma_px=sigma_px, angle_deg=angle_deg) - level, 0.0, 0.99)


def slanted_edge_reflectance(rows: slice, cols: slice, *, shape, sigma_px: float,
                             angle_deg: float = EDGE_ANGLE_DEG) -> np.ndarray:
    """Pixel means of a blurred straight edge through the centre of a ``shape`` chart, exactly.

    The edge runs ``angle_deg`` off the columns (dark left, light right). Blurred by the Gaussian PSF
    the step is ``Phi(d / sigma)``, d the signed distance to the edge; its mean over the unit pixel
    square is the second difference of ``G2(u) = ((u^2 + 1) Phi(u) + u phi(u)) / 2`` (the second
    antiderivative of Phi) at the square's corners, divided by ``a b``, the rates of ``d / sigma``
    along the columns and the rows. The angle must not be 0 (``a b`` would vanish).
    """
    t = np.deg2rad(angle_deg)
    centre_r, centre_c = (shape[0] - 1) / 2, (shape[1] - 1) / 2
    r = np.arange(rows.start, rows.stop, dtype=np.float64)[:, None] - centre_r
    c = np.arange(cols.start, cols.stop, dtype=np.float64)[None, :] - centre_c
    a, b = np.cos(t) / sigma_px, -np.sin(t) / sigma_px
    u0 = a * c + b * r

    def g2(u):
        return ((u**2 + 1) * special.ndtr(u) + u * np.exp(-u**2 / 2) / np.sqrt(2 * np.pi)) / 2

    mean = (g2(u0 + a / 2 + b / 2) - g2(u0 + a / 2 - b / 2) - g2(u0 - a / 2 + b / 2) + g2(u0 - a / 2 - b / 2)) / (a * b)
    return EDGE_DARK + (EDGE_LIGHT - EDGE_DARK) * mean


def distort(points_xy, *, shape, k1: float = 0.0, k2: float = 0.0) -> np.ndarray:
    """Brown's radial distortion ``p_d = c + (p - c)(1 + k1 rho^2 + k2 rho^4)`` of points (n, 2) in px.

    ``c`` is the image centre and ``rho = |p - c| / R``, R its half-diagonal, so ``k1`` is the
    relative displacement of a point at the image's corner (negative: barrel, positive: pincushion).
    """
    centre, radius = _centre_radius(shape)
    p = np.asarray(points_xy, dtype=np.float64) - centre
    rho2 = np.sum(p**2, axis=-1, keepdims=True) / radius**2
    return centre + p * (1 + k1 * rho2 + k2 * rho2**2)


def undistort(points_xy, *, shape, k1: float = 0.0, k2: float = 0.0, iterations: int = 8) -> np.ndarray:
    """The inverse of ``distort`` by Newton's method on the radius (converged to 1e-12 px in 8 steps)."""
    centre, radius = _centre_radius(shape)
    p = np.asarray(points_xy, dtype=np.float64) - centre
    rho_d = np.linalg.norm(p, axis=-1, keepdims=True) / radius
    rho = rho_d.copy()
    for _ in range(iterations):
        rho -= (rho * (1 + k1 * rho**2 + k2 * rho**4) - rho_d) / (1 + 3 * k1 * rho**2 + 5 * k2 * rho**4)
    scale = np.divide(rho, rho_d, out=np.ones_like(rho), where=rho_d > 0)
    return centre + p * scale


def _centre_radius(shape):
    rows, cols = shape
    return np.array([(cols - 1) / 2, (rows - 1) / 2]), np.hypot(cols, rows) / 2


def board_corners(shape, *, corners=CORNERS, square_px: float, rotation_deg: float = 0.0) -> np.ndarray:
    """Ideal (undistorted) corner positions (rows * columns, 2) in (x, y) px, row by row.

    The board of ``corners + 1`` squares is centred on the chart and turned by ``rotation_deg``.
    """
    nx, ny = corners
    i, j = np.meshgrid(np.arange(nx) - (nx - 1) / 2, np.arange(ny) - (ny - 1) / 2)
    t = np.deg2rad(rotation_deg)
    x, y = i.ravel() * square_px, j.ravel() * square_px
    centre, _ = _centre_radius(shape)
    return centre + np.column_stack([x * np.cos(t) - y * np.sin(t), x * np.sin(t) + y * np.cos(t)])


def _board_reflectance(rows: slice, cols: slice, *, shape, corners, square_px, rotation_deg, k1, k2, sigma_px):
    """Mean reflectance of each pixel of a tile: ``SUPERSAMPLING``^2 samples of the blurred, undistorted board.

    In the board's frame (u, v, in squares from its outer corner) the dark squares are
    ``A(u) B(v) (1 + s(u) s(v)) / 2``, A and B the board's extent and s the +-1 square wave of the
    squares' parity: a sum of two separable terms, so the Gaussian PSF (separable in any rotated
    frame) blurs each factor alone, into sums of ``Phi`` (``_blurred_square_wave``). The samples
    are taken at the undistorted positions of points spread over each pixel, so the blur is the
    board's: it scales with the distortion's local magnification (radially 1 + 3 k1 rho^2 + 5 k2 rho^4).
    """
    s = SUPERSAMPLING
    offsets = (np.arange(s) + 0.5) / s - 0.5
    r = (np.arange(rows.start, rows.stop)[:, None] + offsets[None, :]).ravel()
    c = (np.arange(cols.start, cols.stop)[:, None] + offsets[None, :]).ravel()
    cc, rr = np.meshgrid(c, r)
    ideal = undistort(np.stack([cc, rr], axis=-1), shape=shape, k1=k1, k2=k2)
    centre, _ = _centre_radius(shape)
    t = np.deg2rad(rotation_deg)
    p = ideal - centre
    u = (p[..., 0] * np.cos(t) + p[..., 1] * np.sin(t)) / square_px + (corners[0] + 1) / 2
    v = (-p[..., 0] * np.sin(t) + p[..., 1] * np.cos(t)) / square_px + (corners[1] + 1) / 2
    width = sigma_px / square_px
    (extent_u, wave_u), (extent_v, wave_v) = (_blurred_square_wave(u, corners[0] + 1, width),
                                              _blurred_square_wave(v, corners[1] + 1, width))
    dark = (extent_u * extent_v + wave_u * wave_v) / 2
    samples = BOARD_LIGHT - (BOARD_LIGHT - BOARD_DARK) * dark
    return samples.reshape(rows.stop - rows.start, s, cols.stop - cols.start, s).mean(axis=(1, 3))


def _blurred_square_wave(u, squares: int, width: float):
    """The extent ``A`` of ``squares`` unit squares from 0 and their parity wave ``A s`` (+1 on even squares),
    each convolved with a Gaussian of standard deviation ``width``.

    The wave is a sum of steps, ``2 (-1)^b`` at the inner boundaries b, +1 at 0 and ``(-1)^squares``
    at ``squares``: each blurs into ``Phi((u - b) / width)``. Only the boundaries within
    ``reach`` squares count; those farther left add their unblurred sum (Phi = 1 to 1e-7).
    """
    extent = special.ndtr(u / width) - special.ndtr((u - squares) / width)
    reach = int(np.ceil(5 * width)) + 1
    left = np.floor(u) - reach  # the square whose value the boundaries left of it sum to
    wave = np.where((left >= 0) & (left < squares), np.where(left % 2 == 0, 1.0, -1.0), 0.0)
    for offset in range(1, 2 * reach + 1):
        b = left + offset
        jump = np.where(b == 0, 1.0, np.where(b % 2 == 0, 2.0, -2.0))
        jump = np.where(b == squares, (-1.0) ** squares, jump)
        jump[(b < 0) | (b > squares)] = 0.0
        wave += jump * special.ndtr((u - b) / width)
    return extent, wave


def write_chart(path, shape, reflectance, *, seed: int, stream: int, dpi: float, tile: int = TILE) -> pathlib.Path:
    """Scan a chart to a tiled 16-bit RGB TIFF, one tile at a time.

    ``reflectance(rows, cols)`` gives the chart's pixel-mean reflectance (through the optics) on a
    window of slices; it is scaled to counts like the white paper (``WHITE_DN`` at reflectance
    ``WHITE_REFLECTANCE``) and exposed per channel with independent noise (``Scanner.expose``).
    """
    rows, cols = shape
    gain = WHITE_DN / WHITE_REFLECTANCE
    tile_rows, tile_cols = (min(tile, -(-n // 16) * 16) for n in shape)  # a small chart is one small tile

    def tiles():
        for r0 in range(0, rows, tile_rows):
            for c0 in range(0, cols, tile_cols):
                r1, c1 = min(r0 + tile_rows, rows), min(c0 + tile_cols, cols)
                counts = reflectance(slice(r0, r1), slice(c0, c1)) * gain
                rng = np.random.default_rng([seed, stream, r0, c0])
                padded = np.zeros((tile_rows, tile_cols, 3), np.uint16)
                padded[:r1 - r0, :c1 - c0] = Scanner.expose(np.repeat(counts[..., None], 3, axis=-1), rng)
                yield padded

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tifffile.TiffWriter(path, bigtiff=rows * cols * 6 > 2**31) as tif:
        tif.write(tiles(), shape=(rows, cols, 3), dtype=np.uint16, tile=(tile_rows, tile_cols), photometric="rgb",
                  planarconfig="contig", resolution=(dpi, dpi), resolutionunit="INCH", metadata=None)
    return path


def simulate_charts(out_dir, *, edge_shape=(400, 300), board_shape=None, sigma_px: float = 1.0,
                    angle_deg: float = EDGE_ANGLE_DEG, corners=CORNERS, square_px: float = 16.0,
                    rotation_deg: float = 1.0, k1: float = 0.0, k2: float = 0.0, seed: int = 0,
                    dpi: float = 600.0) -> dict:
    """Write ``slanted_edge.tif``, ``checkerboard.tif`` and ``truth.json`` (the known answers) into a folder.

    Parameters
    ----------
    out_dir : path
        Folder to create or fill.
    edge_shape : (int, int)
        Rows and columns of the slanted-edge chart.
    board_shape : (int, int), optional
        Rows and columns of the checkerboard; default the board's squares plus a margin of 1.5
        squares on every side.
    sigma_px : float
        Standard deviation of the Gaussian PSF, in pixels, of both charts.
    angle_deg : float
        Angle of the edge to the pixel columns, 1 to 20 degrees.
    corners : (int, int)
        Inner corners of the checkerboard (columns, rows).
    square_px : float
        Side of a checkerboard square on the chart, px (before distortion).
    rotation_deg : float
        Turn of the board on the bed.
    k1, k2 : float
        Radial distortion of the checkerboard's scan (``distort``); 0 for a scanner.
    seed : int
        Seed of the noise.
    dpi : float
        Resolution written in the TIFFs (pixel pitch 25.4 / dpi mm).

    Returns
    -------
    dict
        What ``truth.json`` holds: the parameters, the analytic MTF50 and MTF10 (cycles/px) and the
        true corner positions (x, y) in px, row by row.
    """
    if not 1.0 <= abs(angle_deg) <= 20.0:
        raise PaintscanError(f"edge angle {angle_deg:g} degrees: give 1 to 20 degrees off the columns")
    if not sigma_px > 0 or not square_px >= 4 or min(corners) < 3:
        raise PaintscanError("sigma_px must be positive, square_px at least 4, and at least 3 x 3 corners")
    nx, ny = corners
    if board_shape is None:
        board_shape = (int(np.ceil((ny + 4) * square_px)), int(np.ceil((nx + 4) * square_px)))
    board_shape = tuple(int(n) for n in board_shape)
    ideal = board_corners(board_shape, corners=corners, square_px=square_px, rotation_deg=rotation_deg)
    true = distort(ideal, shape=board_shape, k1=k1, k2=k2)
    _check_distortion(board_shape, k1, k2)
    margin = np.min(np.concatenate([true, np.array(board_shape[::-1]) - 1 - true]))
    if margin < 1.5 * square_px:
        raise PaintscanError(f"the checkerboard comes within {margin:.0f} px of the chart's side; "
                             f"give a board_shape with a margin of at least 1.5 squares ({1.5 * square_px:.0f} px)")
    out = pathlib.Path(out_dir)
    edge_shape = tuple(int(n) for n in edge_shape)
    write_chart(out / "slanted_edge.tif", edge_shape,
                lambda r, c: slanted_edge_reflectance(r, c, shape=edge_shape, sigma_px=sigma_px, angle_deg=angle_deg),
                seed=seed, stream=EDGE_STREAM, dpi=dpi)
    write_chart(out / "checkerboard.tif", board_shape,
                lambda r, c: _board_reflectance(r, c, shape=board_shape, corners=corners, square_px=square_px,
                                                rotation_deg=rotation_deg, k1=k1, k2=k2, sigma_px=sigma_px),
                seed=seed, stream=BOARD_STREAM, dpi=dpi)
    truth = {
        "sigma_px": sigma_px, "angle_deg": angle_deg, "dpi": dpi, "seed": seed,
        "mtf50_cy_px": analytic_mtf_crossing(0.5, sigma_px=sigma_px, angle_deg=angle_deg),
        "mtf10_cy_px": analytic_mtf_crossing(0.1, sigma_px=sigma_px, angle_deg=angle_deg),
        "mtf": "exp(-2 pi^2 sigma^2 f^2) |sinc(f cos angle) sinc(f sin angle)|, f in cycles/px along the edge normal",
        "corners": list(corners), "square_px": square_px, "rotation_deg": rotation_deg, "k1": k1, "k2": k2,
        "distortion": "p_d = c + (p - c)(1 + k1 rho^2 + k2 rho^4), rho = |p - c| / half-diagonal",
        "corner_xy_px": true.round(6).tolist(),
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=1))
    return truth


def _check_distortion(shape, k1, k2):
    """Refuse a distortion that folds the chart: ``rho (1 + k1 rho^2 + k2 rho^4)`` must rise out to its corners."""
    rho = np.linspace(0, 1.05, 200)
    if np.any(1 + 3 * k1 * rho**2 + 5 * k2 * rho**4 <= 0.05):
        raise PaintscanError(f"k1 = {k1:g}, k2 = {k2:g} fold the image before its corners; use smaller values")


def name_charts_in_scanset(scanset_dir, *, folder: str = "charts", corners=CORNERS,
                           picture_height_mm: float | None = None, write: bool = True) -> pathlib.Path:
    """Add a ``charts`` entry naming ``folder``'s two charts to a scan set's ``scanset.yaml`` (docs/scanset.md).

    The entry is appended as text, so the rest of the file (comments included) stays as it was; a
    file that already names other charts is refused, one that names these is left alone. With
    ``write=False`` it only checks that the entry can be added (call it so before writing charts).
    """
    import yaml

    path = pathlib.Path(scanset_dir) / "scanset.yaml"
    entry = {"slanted_edge": f"{folder}/slanted_edge.tif", "checkerboard": f"{folder}/checkerboard.tif",
             "checkerboard_corners": [int(n) for n in corners]}
    if picture_height_mm is not None:
        entry["picture_height_mm"] = float(picture_height_mm)
    config = yaml.safe_load(path.read_text()) or {}
    if "charts" in config:
        if config["charts"] != entry:
            raise PaintscanError(f"{path}: already names other charts; remove its charts entry first")
        return path
    if not write:
        return path
    text = path.read_text()
    path.write_text(text + ("" if text.endswith("\n") else "\n")
                    + yaml.safe_dump({"charts": entry}, sort_keys=False, default_flow_style=None))
    return path
