"""The scan set: ``scanset.yaml`` and the files it names (docs/scanset.md).

``load_scanset`` reads and checks everything before any work starts, so that a
typo in the YAML or a damaged TIFF is reported in one line naming the file,
not discovered an hour into a run.
"""

from __future__ import annotations

import csv
import string
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from paintscan_dask.model.conventions import DEFAULT_INCIDENCE_DEG, WAVELENGTHS, band_names
from paintscan_dask.errors import ScanSetError
from paintscan_dask.io.tiff import ScanInfo, inspect_scan

SCANSET_FILE = "scanset.yaml"
MM_PER_INCH = 25.4

_REQUIRED = ("painting", "directions_deg", "lamps", "scans", "white", "white_reflectance", "responses")
_OPTIONAL = ("pixel_pitch_mm", "dpi", "reference_direction", "reflectance_prior", "laser_heights",
             "spectro_points", "spectro_radius_mm", "truth", "charts")
DEFAULT_SPECTRO_RADIUS_MM = 0.5
MIN_DIRECTIONS = 3
"""Three lights not in one plane fix a normal (Eq. 9); directions are the lights' azimuths."""
CHART_KEYS = ("slanted_edge", "slanted_edge_roi", "picture_height_mm", "checkerboard", "checkerboard_corners")


@dataclass(frozen=True)
class Charts:
    """Scans of test charts (docs/system.md), checked as 16-bit RGB TIFFs; None where not given."""

    slanted_edge: ScanInfo | None = None
    slanted_edge_roi: tuple[int, int, int, int] | None = None  # row0, row1, col0, col1
    picture_height_mm: float | None = None
    checkerboard: ScanInfo | None = None
    checkerboard_corners: tuple[int, int] | None = None  # inner corners: columns, rows


@dataclass(frozen=True)
class Lamp:
    name: str
    azimuth_deg: float
    incidence_deg: float = DEFAULT_INCIDENCE_DEG


@dataclass(frozen=True)
class ScanSet:
    """A checked scan set. Spectra are on ``conventions.WAVELENGTHS``."""

    root: Path
    painting: str
    pixel_pitch_mm: float
    directions_deg: tuple[float, ...]
    reference_direction: float
    lamps: tuple[Lamp, ...]
    scans: dict  # (direction, lamp name) -> ScanInfo
    whites: dict  # (direction, lamp name) -> ScanInfo; direction is None when white is per lamp only
    white_reflectance: np.ndarray  # (61,)
    responses: np.ndarray  # (bands, 61): H_i(lambda) as tabulated, band order lamp-major
    prior: np.ndarray | None = None  # (samples, 61)
    laser: np.ndarray | None = None  # (points, 3): x_mm, y_mm, height_um
    spectro_xy_mm: np.ndarray | None = None  # (points, 2)
    spectro: np.ndarray | None = None  # (points, 61)
    spectro_radius_mm: float = DEFAULT_SPECTRO_RADIUS_MM  # radius of the spectrophotometer's spot
    truth: Path | None = None
    config: dict = field(default_factory=dict)
    charts: Charts | None = None

    @property
    def lamp_names(self) -> tuple[str, ...]:
        return tuple(lamp.name for lamp in self.lamps)

    @property
    def bands(self) -> list[str]:
        return band_names(self.lamp_names)

    @property
    def shape(self) -> tuple[int, int]:
        return next(iter(self.scans.values())).shape

    @property
    def white_per_direction(self) -> bool:
        return next(iter(self.whites))[0] is not None

    def white_for(self, direction: float, lamp: str) -> ScanInfo:
        return self.whites[(direction if self.white_per_direction else None, lamp)]


def load_scanset(path) -> ScanSet:
    """Read and check a scan set folder (or its ``scanset.yaml``).

    Raises
    ------
    ScanSetError
        On the first problem found, naming the file and what is wrong.
    """
    path = Path(path)
    yaml_path = path if path.suffix in (".yaml", ".yml") else path / SCANSET_FILE
    root = yaml_path.parent
    config = _read_yaml(yaml_path)
    where = yaml_path

    missing = [k for k in _REQUIRED if k not in config]
    if missing:
        raise ScanSetError(where, f"missing key(s): {', '.join(missing)}")
    unknown = sorted(set(config) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise ScanSetError(where, f"unknown key(s): {', '.join(unknown)}; valid keys: "
                                  f"{', '.join(_REQUIRED + _OPTIONAL)}")

    pitch = _pixel_pitch(config, where)
    directions = _directions(config, where)
    reference = _number(config.get("reference_direction", directions[0]), "reference_direction", where)
    if reference not in directions:
        raise ScanSetError(where, f"reference_direction {reference:g} is not one of directions_deg")
    lamps = _lamps(config.get("lamps"), where)
    lamp_names = [lamp.name for lamp in lamps]

    scans = {}
    for d in directions:
        for lamp in lamp_names:
            scans[(d, lamp)] = inspect_scan(_template_path(root, config, "scans", d, lamp, where))
    whites = {}
    per_direction = "{direction" in str(config["white"])
    for d in directions if per_direction else [None]:
        for lamp in lamp_names:
            whites[(d, lamp)] = inspect_scan(_template_path(root, config, "white", d, lamp, where))
    _check_same_shape([*scans.values(), *whites.values()])

    bands = band_names(lamp_names)
    responses = _spectral_columns(_inside(root, config["responses"], "responses", where), bands)
    white_reflectance = _white_reflectance(root, config["white_reflectance"], where)
    prior = laser = spectro_xy = spectro = truth = None
    if config.get("reflectance_prior") is not None:
        prior_path = _inside(root, config["reflectance_prior"], "reflectance_prior", where)
        prior = _spectral_columns(prior_path, None, value_range=(0.0, 1.5))
    rows, cols = next(iter(scans.values())).shape
    extent = ((cols - 1) * pitch, (rows - 1) * pitch)
    if config.get("laser_heights") is not None:
        laser_path = _inside(root, config["laser_heights"], "laser_heights", where)
        laser = _points_table(laser_path, ["x_mm", "y_mm", "height_um"], extent)
    if config.get("spectro_points") is not None:
        spectro_path = _inside(root, config["spectro_points"], "spectro_points", where)
        spectro_xy, spectro = _spectro_table(spectro_path, extent)
    spectro_radius = _number(config.get("spectro_radius_mm", DEFAULT_SPECTRO_RADIUS_MM), "spectro_radius_mm", where)
    if not spectro_radius > 0:
        raise ScanSetError(where, "spectro_radius_mm must be positive")
    if config.get("truth") is not None:
        truth = _inside(root, config["truth"], "truth", where, must_exist=False)
    charts = _charts(root, config["charts"], where) if config.get("charts") is not None else None

    return ScanSet(
        root=root, painting=str(config["painting"]), pixel_pitch_mm=pitch,
        directions_deg=tuple(directions), reference_direction=reference, lamps=tuple(lamps),
        scans=scans, whites=whites, white_reflectance=white_reflectance, responses=responses,
        prior=prior, laser=laser, spectro_xy_mm=spectro_xy, spectro=spectro, spectro_radius_mm=spectro_radius,
        truth=truth, config=config, charts=charts,
    )


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ScanSetError(path, "no such file (a scan set is a folder holding scanset.yaml)")
    try:
        config = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise ScanSetError(path, f"malformed YAML{where}: {getattr(exc, 'problem', exc)}") from None
    except UnicodeDecodeError:
        raise ScanSetError(path, "not a text file") from None
    if not isinstance(config, dict):
        raise ScanSetError(path, "must be a YAML mapping of keys to values")
    return config


def _number(value, key: str, where: Path) -> float:
    """``value`` as a finite float, else a ``ScanSetError`` naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScanSetError(where, f"{key} must be a number, got {_shown(value)}")
    try:
        number = float(value)
    except OverflowError:
        number = float("inf")
    if not np.isfinite(number):
        raise ScanSetError(where, f"{key} must be a finite number, got {_shown(value)}")
    return number


def _shown(value, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for one-line messages."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _pixel_pitch(config: dict, where: Path) -> float:
    if ("pixel_pitch_mm" in config) == ("dpi" in config):
        raise ScanSetError(where, "give exactly one of pixel_pitch_mm and dpi")
    if "dpi" in config:
        dpi = _number(config["dpi"], "dpi", where)
        pitch = MM_PER_INCH / dpi if dpi > 0 else 0.0
    else:
        pitch = _number(config["pixel_pitch_mm"], "pixel_pitch_mm", where)
    if not pitch > 0:
        raise ScanSetError(where, "the pixel pitch (pixel_pitch_mm or dpi) must be positive")
    return pitch


def _directions(config: dict, where: Path) -> list[float]:
    values = config["directions_deg"]
    if not isinstance(values, list) or not values:
        raise ScanSetError(where, "directions_deg must be a non-empty list of angles in degrees")
    directions = [_number(v, "each of directions_deg", where) for v in values]
    if len(set(directions)) != len(directions):
        raise ScanSetError(where, "directions_deg lists a direction twice")
    if len(directions) < MIN_DIRECTIONS:
        raise ScanSetError(where, f"directions_deg lists {len(directions)} direction(s); photometric stereo needs "
                                  f"at least {MIN_DIRECTIONS} (any angles)")
    return directions


def _lamps(value, where: Path) -> list[Lamp]:
    if not isinstance(value, dict) or not value:
        raise ScanSetError(where, "lamps must map lamp names to {azimuth_deg, incidence_deg}")
    lamps = []
    for name, geometry in value.items():
        if not isinstance(name, str) or not name.isidentifier():
            raise ScanSetError(where, f"lamp name {name!r} must be a plain word (letters, digits, _)")
        if not isinstance(geometry, dict) or "azimuth_deg" not in geometry:
            raise ScanSetError(where, f"lamp {name!r} needs azimuth_deg (and optionally incidence_deg)")
        extra = set(geometry) - {"azimuth_deg", "incidence_deg"}
        if extra:
            raise ScanSetError(where, f"lamp {name!r} has unknown key(s): {', '.join(sorted(extra))}")
        incidence = _number(geometry.get("incidence_deg", DEFAULT_INCIDENCE_DEG), "incidence_deg", where)
        if not 0 < incidence < 90:
            raise ScanSetError(where, f"lamp {name!r}: incidence_deg must lie between 0 and 90")
        lamps.append(Lamp(name, _number(geometry["azimuth_deg"], "azimuth_deg", where), incidence))
    return lamps


def _format_direction(direction: float):
    return int(direction) if float(direction).is_integer() else direction


def _template_path(root: Path, config: dict, key: str, direction, lamp: str, where: Path) -> Path:
    template = config[key]
    if not isinstance(template, str):
        raise ScanSetError(where, f"{key} must be a path template string")
    try:
        fields = {f for _, f, _, _ in string.Formatter().parse(template) if f is not None}
    except ValueError as exc:
        raise ScanSetError(where, f"{key}: {template!r} is not a path template ({exc})") from None
    allowed = {"lamp", "direction"}
    if fields - allowed:
        raise ScanSetError(where, f"{key}: unknown placeholder(s) {sorted(fields - allowed)}; use {{lamp}}, {{direction}}")
    if key == "scans" and fields != allowed:
        raise ScanSetError(where, "scans must name both {direction} and {lamp}")
    if key == "white" and "lamp" not in fields:
        raise ScanSetError(where, "white must name {lamp} (and may name {direction})")
    try:
        relative = template.format(direction=_format_direction(direction) if direction is not None else 0,
                                   lamp=lamp)
    except (ValueError, TypeError) as exc:
        raise ScanSetError(where, f"{key}: cannot fill template {template!r} ({exc})") from None
    return _inside(root, relative, key, where, must_exist=False)


def _inside(root: Path, relative, key: str, where: Path, *, must_exist: bool = True) -> Path:
    """``root / relative``, refusing paths that leave the scan-set folder."""
    if not isinstance(relative, str) or not relative:
        raise ScanSetError(where, f"{key} must be a relative path")
    path = (root / relative).resolve()
    if not path.is_relative_to(root.resolve()):
        raise ScanSetError(where, f"{key}: {relative!r} resolves outside the scan-set folder")
    if must_exist and not path.is_file():
        raise ScanSetError(root / relative, f"no such file (named by {key} in {where.name})")
    return path


def _charts(root: Path, value, where: Path) -> Charts:
    """The ``charts`` mapping: chart scans (any shape of their own) and how to measure them."""
    if not isinstance(value, dict):
        raise ScanSetError(where, f"charts must map {', '.join(CHART_KEYS)} to values")
    unknown = sorted(set(value) - set(CHART_KEYS))
    if unknown:
        raise ScanSetError(where, f"charts: unknown key(s): {', '.join(map(str, unknown))}; valid keys: "
                                  f"{', '.join(CHART_KEYS)}")
    if value.get("slanted_edge") is None and value.get("checkerboard") is None:
        raise ScanSetError(where, "charts must name a slanted_edge or a checkerboard scan (or both)")
    scans = {key: inspect_scan(_inside(root, value[key], f"charts: {key}", where)) if value.get(key) is not None
             else None for key in ("slanted_edge", "checkerboard")}
    height = value.get("picture_height_mm")
    if height is not None:
        height = _number(height, "charts: picture_height_mm", where)
        if not height > 0:
            raise ScanSetError(where, "charts: picture_height_mm must be positive")
    roi = _integers(value.get("slanted_edge_roi"), 4, "charts: slanted_edge_roi", where)
    if roi is not None:
        edge = scans["slanted_edge"]
        if edge is None:
            raise ScanSetError(where, "charts: slanted_edge_roi needs a slanted_edge scan")
        r0, r1, c0, c1 = roi
        if not (0 <= r0 < r1 <= edge.rows and 0 <= c0 < c1 <= edge.cols):
            raise ScanSetError(where, f"charts: slanted_edge_roi {list(roi)} is not a window [row0, row1, col0, "
                                      f"col1] inside the {edge.rows} x {edge.cols} px of {edge.path.name}")
    corners = _integers(value.get("checkerboard_corners"), 2, "charts: checkerboard_corners", where)
    if corners is not None and min(corners) < 3:
        raise ScanSetError(where, "charts: checkerboard_corners must count at least 3 x 3 inner corners")
    return Charts(slanted_edge=scans["slanted_edge"], slanted_edge_roi=roi, picture_height_mm=height,
                  checkerboard=scans["checkerboard"], checkerboard_corners=corners)


def _integers(value, count: int, key: str, where: Path) -> tuple[int, ...] | None:
    """A list of ``count`` whole numbers as a tuple, None if absent."""
    if value is None:
        return None
    if (not isinstance(value, list) or len(value) != count
            or any(isinstance(v, bool) or not isinstance(v, int) for v in value)):
        raise ScanSetError(where, f"{key} must be a list of {count} whole numbers, got {_shown(value)}")
    return tuple(value)


def _check_same_shape(infos: list[ScanInfo]) -> None:
    first = infos[0]
    for info in infos[1:]:
        if info.shape != first.shape:
            raise ScanSetError(info.path, f"{info.rows} x {info.cols} px differs from "
                                          f"{first.rows} x {first.cols} px of {first.path.name}; all scans must share one shape")


def read_csv_table(path: Path) -> tuple[list[str], np.ndarray]:
    """A CSV with one header line and numeric rows: (column names, (rows, cols) float64)."""
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and any(cell.strip() for cell in r)]
    except (OSError, UnicodeDecodeError) as exc:
        raise ScanSetError(path, f"cannot read CSV ({exc})") from None
    if len(rows) < 2:
        raise ScanSetError(path, "needs a header line and at least one row of numbers")
    header = [h.strip() for h in rows[0]]
    values = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ScanSetError(path, f"line {i} has {len(row)} fields, the header has {len(header)}")
        try:
            values[i - 2] = [float(cell) for cell in row]
        except ValueError:
            raise ScanSetError(path, f"line {i} holds a value that is not a number") from None
    if not np.all(np.isfinite(values)):
        raise ScanSetError(path, "holds NaN or infinite values")
    return header, values


def _to_grid(path: Path, wavelengths: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Interpolate columns tabulated at ``wavelengths`` onto WAVELENGTHS."""
    if np.any(np.diff(wavelengths) <= 0):
        raise ScanSetError(path, "wavelengths must increase from row to row")
    if wavelengths[0] > WAVELENGTHS[0] or wavelengths[-1] < WAVELENGTHS[-1]:
        raise ScanSetError(path, f"covers {wavelengths[0]:g}..{wavelengths[-1]:g} nm; need 400..700 nm")
    return np.stack([np.interp(WAVELENGTHS, wavelengths, column) for column in values.T])


def _spectral_columns(path: Path, wanted: list[str] | None, value_range=None) -> np.ndarray:
    """Columns of a ``wavelength_nm, ...`` CSV on WAVELENGTHS, shape (columns, 61)."""
    header, values = read_csv_table(path)
    if header[0] != "wavelength_nm":
        raise ScanSetError(path, f"first column must be wavelength_nm, not {header[0]!r}")
    names = header[1:]
    if wanted is not None:
        missing = [b for b in wanted if b not in names]
        if missing:
            raise ScanSetError(path, f"missing band column(s) {', '.join(missing)}; "
                                     f"expected {', '.join(wanted)}")
        values = np.column_stack([values[:, 0]] + [values[:, 1 + names.index(b)] for b in wanted])
    elif not names:
        raise ScanSetError(path, "has no sample columns after wavelength_nm")
    spectra = _to_grid(path, values[:, 0], values[:, 1:])
    if value_range is not None and (spectra.min() < value_range[0] or spectra.max() > value_range[1]):
        raise ScanSetError(path, f"values outside {value_range[0]}..{value_range[1]}; "
                                 "give reflectance factors (0..1), not percent")
    if wanted is not None and np.any(spectra.sum(axis=1) <= 0):
        raise ScanSetError(path, "a band's response is zero everywhere")
    return spectra


def _white_reflectance(root: Path, value, where: Path) -> np.ndarray:
    if isinstance(value, str):
        path = _inside(root, value, "white_reflectance", where)
        header, values = read_csv_table(path)
        if header != ["wavelength_nm", "reflectance"]:
            raise ScanSetError(path, "header must be wavelength_nm,reflectance")
        spectrum = _to_grid(path, values[:, 0], values[:, 1:])[0]
    else:
        spectrum = np.full(WAVELENGTHS.size, _number(value, "white_reflectance", where))
    if np.any(spectrum <= 0) or np.any(spectrum > 1.5):
        raise ScanSetError(where, "white_reflectance must lie in (0, 1.5]; give a factor, not percent")
    return spectrum


def _points_table(path: Path, columns: list[str], extent) -> np.ndarray:
    header, values = read_csv_table(path)
    if header != columns:
        raise ScanSetError(path, f"header must be {','.join(columns)}, not {','.join(header)}")
    _check_extent(path, values[:, :2], extent)
    return values


def _spectro_table(path: Path, extent) -> tuple[np.ndarray, np.ndarray]:
    header, values = read_csv_table(path)
    if header[:2] != ["x_mm", "y_mm"] or len(header) < 4:
        raise ScanSetError(path, "header must be x_mm,y_mm, then one column per wavelength in nm")
    try:
        wavelengths = np.array([float(h) for h in header[2:]])
    except ValueError:
        raise ScanSetError(path, "columns after x_mm,y_mm must be wavelengths in nm") from None
    _check_extent(path, values[:, :2], extent)
    return values[:, :2], _to_grid(path, wavelengths, values[:, 2:].T)


def _check_extent(path: Path, xy: np.ndarray, extent) -> None:
    outside = (xy[:, 0] < 0) | (xy[:, 0] > extent[0]) | (xy[:, 1] < 0) | (xy[:, 1] > extent[1])
    if np.any(outside):
        i = int(np.argmax(outside))
        raise ScanSetError(path, f"point on line {i + 2} at ({xy[i, 0]:g}, {xy[i, 1]:g}) mm lies outside "
                                 f"the scan (0..{extent[0]:g} x 0..{extent[1]:g} mm)")
