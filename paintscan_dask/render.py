"""``paintscan render``: the painting relit (spectral Cook-Torrance, cast shadows) and written as an sRGB image.

The dask layer of ``kernels.rendering``: the painting (or a region of it, ``products.select_region``) is
cut into windows of whole reflectance chunks; each window is one dask task that reads its reflectance,
its height with a halo as wide as the longest shadow (``shadow_halo``) and, with photometric normals,
its normals, straight from the archive, and returns its tile of the image. A row of windows is computed
at a time (in parallel) and streamed to the writer (``io.tiff_from_strips``, ``exports.png``) before the
next one starts.

Memory is bounded by the window, not the painting: per running task one window of reflectance as stored
(uint16, 32 MiB at 512 x 512 px; ``DecodedWindow`` turns it into float32 64 rows at a time), its height
window (``halo`` px wider on every side) and a few float64 planes of the window; plus one row of
finished tiles (3 float32 values per pixel of the output's width) and the writer's row of tiles.

From radiance to code values: ``kernels.rendering`` gives CIE XYZ with Y = 1 for the perfect diffuser
lit at normal incidence; the exposure multiplies it (by default ``1 / cos(incidence)``, so a flat
perfect diffuser under the scene's light is white), then the sRGB matrix (IEC 61966-2-1, D65 white)
and transfer function, clipped to [0, 1]. There is no white balance: under another illuminant than
D65 the image takes the light's colour, as a daylight-balanced photograph would.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import dask
import numpy as np
import xarray as xr
import zarr

from paintscan_dask import __version__
from paintscan_dask.errors import PaintscanError
from paintscan_dask.kernels.cast_shadow import shadow_reach_px
from paintscan_dask.kernels.cook_torrance import CS_OVER_CD, REFRACTIVE_INDEX, ROUGHNESS_M
from paintscan_dask.kernels.rendering import render_tile
from paintscan_dask.model import colour as cie
from paintscan_dask.model.conventions import UM_PER_MM, WAVELENGTHS, light_vector
from paintscan_dask.parameters import Number, check_choice

log = logging.getLogger("paintscan")

DEFAULT_ILLUMINANT = "D65"
"""The paper's "artificial sunlight lamp" has no published spectrum; CIE D65 (daylight) is also the white of
sRGB and of the archive's ``rgb`` preview, so a flat painting renders in the preview's colours."""
DEFAULT_AZIMUTH_DEG = 270.0
"""Light from the top of the image (azimuth from +x toward +y, and y runs down): the paper's "from the upper
direction" (Figs. 11-12)."""
DEFAULT_INCIDENCE_DEG = 80.0
"""The paper's incidence for Figs. 11-12, 80 degrees from the vertical: grazing, so the relief casts shadows."""
MAX_HALO_PX = 1024
"""Longest cast shadow followed (px). The halo is the relief's range times tan(incidence) over the pitch;
capped here, a 512 px window's height window stays (512 + 2048)^2 px (50 MiB in float64) and its march at
1024 steps. Longer shadows are cut short, with a warning in the log."""
MAX_SCALE = 1024
"""Largest ``scale``: a window holds whole blocks, so it is at least ``scale`` px a side (at 1024, 122 MiB of
uint16 reflectance)."""
NORMALS = ("height", "photometric")
DIMS = {"reflectance": ("wavelength", "y", "x"), "height": ("y", "x"), "normal": ("component", "y", "x")}
"""The archive variables a render reads, with their dims (``docs/archive.md``)."""
FORMATS = {".tif": "tiff16", ".tiff": "tiff16", ".png": "png8"}
"""Output format by suffix: 16-bit RGB TIFF or 8-bit RGB PNG."""


@dataclass(frozen=True)
class Scene:
    """The light, the view and the surface's gloss of a render (angles in degrees, ``docs/conventions.md``).

    ``illuminant`` is a CIE illuminant or light source known to colour-science (``"D65"``, ``"A"``,
    ``"FL11"``, ...) or a CSV file ``wavelength_nm,power``; ``roughness``, ``fresnel_index`` and
    ``specular_ratio`` are the paper's m, n and c_s / c_d; ``exposure`` multiplies XYZ (default
    ``1 / cos(incidence_deg)``); ``normals`` come from the ``height`` (default) or are the archive's
    ``photometric`` ones; ``shadows`` turns cast shadows on or off.
    """

    illuminant: str = DEFAULT_ILLUMINANT
    azimuth_deg: float = DEFAULT_AZIMUTH_DEG
    incidence_deg: float = DEFAULT_INCIDENCE_DEG
    view_azimuth_deg: float = 0.0
    view_incidence_deg: float = 0.0
    roughness: float = ROUGHNESS_M
    fresnel_index: float = REFRACTIVE_INDEX
    specular_ratio: float = CS_OVER_CD
    exposure: float | None = None
    normals: str = "height"
    shadows: bool = True

    def checked(self) -> "Scene":
        """The scene with its exposure filled in; a ``PaintscanError`` names a parameter out of range."""
        specs = {"azimuth_deg": Number(), "incidence_deg": Number(minimum=0, below=90),
                 "view_azimuth_deg": Number(), "view_incidence_deg": Number(minimum=0, below=90),
                 "roughness": Number(above=0), "fresnel_index": Number(above=1), "specular_ratio": Number(minimum=0),
                 "exposure": Number(above=0, optional=True)}
        for name, spec in specs.items():
            try:
                spec.check(getattr(self, name))
            except ValueError as exc:
                raise PaintscanError(f"{name} {getattr(self, name)!r}: must be {exc}") from None
        check_choice("normals", self.normals, NORMALS)
        exposure = self.exposure or 1.0 / math.cos(math.radians(self.incidence_deg))
        return replace(self, exposure=exposure)

    @property
    def light(self) -> np.ndarray:
        return light_vector(self.azimuth_deg, self.incidence_deg)

    @property
    def view(self) -> np.ndarray:
        return light_vector(self.view_azimuth_deg, self.view_incidence_deg)


def illuminant_power(illuminant: str) -> np.ndarray:
    """Relative spectral power (61,) of a named illuminant (``model.spectra.illuminant_spd``) or of a CSV
    ``wavelength_nm,power`` (one header line, interpolated to 400..700 nm in 5 nm steps)."""
    from paintscan_dask.io.scanset import _to_grid, read_csv_table
    from paintscan_dask.errors import ScanSetError
    from paintscan_dask.model.spectra import illuminant_spd

    path = Path(illuminant)
    if path.suffix.lower() != ".csv":
        try:
            return illuminant_spd(illuminant)
        except PaintscanError as exc:
            raise PaintscanError(f"illuminant {illuminant!r}: neither a CSV file (wavelength_nm,power) nor a name "
                                 f"colour-science knows ({str(exc).partition('choose ')[2]})") from None
    if not path.is_file():
        raise PaintscanError(f"illuminant {illuminant}: no such file")
    header, values = read_csv_table(path)
    if header != ["wavelength_nm", "power"]:
        raise ScanSetError(path, "header must be wavelength_nm,power")
    power = _to_grid(path, values[:, 0], values[:, 1:])[0]
    if np.any(power < 0) or not np.any(power > 0):
        raise ScanSetError(path, "the power must be >= 0 and somewhere > 0")
    return power


def shadow_halo(height, *, pitch_mm: float, incidence_deg: float) -> tuple[int, float]:
    """Halo (px) of every window and the relief range (um) it comes from: one cheap pass over ``height``.

    ``(max - min) tan(incidence) / pitch`` rounded up (``kernels.cast_shadow.shadow_reach_px``), at most
    ``MAX_HALO_PX``.
    """
    import dask.array as da

    low, high = dask.compute(da.nanmin(height), da.nanmax(height))
    relief = float(high - low) if np.isfinite(high - low) else 0.0
    reach = shadow_reach_px(relief, pitch_um=pitch_mm * UM_PER_MM, incidence_deg=incidence_deg)
    if reach > MAX_HALO_PX:
        log.warning("the relief (%.0f um) casts shadows up to %d px long at %g degrees; they are cut at %d px",
                    relief, reach, incidence_deg, MAX_HALO_PX)
    return min(reach, MAX_HALO_PX), relief


class DecodedWindow:
    """A window of an archive variable as read from its Zarr array, decoded to float32 the way xarray decodes
    it (CF ``scale_factor``, ``add_offset``; ``_FillValue`` -> NaN) only where it is indexed.

    So a kernel reduces a reflectance window a few rows at a time (``kernels.rendering.diffuse_colour``)
    and never holds a float copy of it: 2 bytes a value for a uint16-packed window, not the 8 + 8 of
    xarray's float64 decoding.
    """

    def __init__(self, raw: np.ndarray, encoding: dict):
        self.raw, self.encoding = raw, encoding
        self.shape, self.ndim, self.dtype = raw.shape, raw.ndim, np.dtype(np.float32)

    def __getitem__(self, index) -> np.ndarray:
        raw = self.raw[index]
        values = raw.astype(np.float32)
        if "scale_factor" in self.encoding:
            values *= np.float32(self.encoding["scale_factor"])
        if "add_offset" in self.encoding:
            values += np.float32(self.encoding["add_offset"])
        fill = self.encoding.get("_FillValue")
        if fill is not None and not (isinstance(fill, float) and math.isnan(fill)):
            values[raw == fill] = np.nan
        return values

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return self[...] if dtype is None else self[...].astype(dtype)


@dataclass(frozen=True)
class Render:
    """A planned render: ``shape`` (rows, cols) of the image, its ``strips()``, and what it was planned with."""

    dataset: xr.Dataset
    stores: dict
    scene: Scene
    weights: np.ndarray
    origin: tuple[int, int]
    size: tuple[int, int]
    window: tuple[int, int]
    scale: int
    halo: int
    relief_um: float
    pitch_mm: float

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(-(-n // self.scale) for n in self.size)

    def description(self) -> dict:
        """What the image shows, as its file records it (JSON in the TIFF's ImageDescription, the PNG's Comment)."""
        scene = {name: getattr(self.scene, name) for name in self.scene.__dataclass_fields__}
        return {"paintscan_render": 1, "software": f"paintscan {__version__}",
                "painting": self.dataset.attrs.get("painting"), "scene": scene, "scale": self.scale,
                "first_pixel_rc": list(self.origin), "pixel_size_mm": self.pitch_mm * self.scale,
                "shadow_halo_px": self.halo, "encoding": "sRGB (IEC 61966-2-1), no white balance; "
                "XYZ x exposure, Y = 1 for the perfect diffuser lit at normal incidence"}

    def _read(self, name: str, index: tuple) -> "DecodedWindow":
        return DecodedWindow(self.stores[name][index], self.dataset[name].encoding)

    def _tile(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """Task: the image tile (rows, cols, 3) float32, gamma-encoded sRGB, of painting pixels r0:r1, c0:c1."""
        ds, scene, h = self.dataset, self.scene, self.halo
        rows, cols = ds.sizes["y"], ds.sizes["x"]
        # at least 1 px around the tile for the normals' central differences
        top, left = max(r0 - max(h, 1), 0), max(c0 - max(h, 1), 0)
        bottom, right = min(r1 + max(h, 1), rows), min(c1 + max(h, 1), cols)
        reflectance = self._read("reflectance", (slice(None), slice(r0, r1), slice(c0, c1)))
        height = np.asarray(self._read("height", (slice(top, bottom), slice(left, right))))
        normal = (np.asarray(self._read("normal", (slice(None), slice(r0, r1), slice(c0, c1))))
                  if scene.normals == "photometric" else None)
        xyz = render_tile(reflectance, height, (r0 - top, c0 - left), pitch_mm=self.pitch_mm, weights=self.weights,
                          light=scene.light, view=scene.view, halo=h, normal=normal, shadows=scene.shadows,
                          roughness=scene.roughness, fresnel_index=scene.fresnel_index,
                          specular_ratio=scene.specular_ratio) * scene.exposure
        if self.scale > 1:
            from paintscan_dask.products import area_mean

            xyz = area_mean(xr.DataArray(xyz, dims=("c", "y", "x")), self.scale).values
        linear = cie.xyz_to_linear_srgb(xyz, axis=0)
        encoded = np.where(np.isnan(linear), np.nan, cie.srgb_encode(linear))
        return np.moveaxis(encoded, 0, -1).astype(np.float32)

    def strips(self):
        """The image as strips (rows, cols, 3) float32, top to bottom: one row of windows, computed in parallel."""
        (y0, x0), (rows, cols), (wr, wc) = self.origin, self.size, self.window
        tile = dask.delayed(self._tile, pure=False)
        for r0 in range(y0, y0 + rows, wr):
            r1 = min(r0 + wr, y0 + rows)
            parts = dask.compute(*[tile(r0, r1, c0, min(c0 + wc, x0 + cols)) for c0 in range(x0, x0 + cols, wc)],
                                 scheduler="threads")
            strip = np.concatenate(parts, axis=1)
            del parts
            yield strip
            del strip  # the writer has it: hold nothing while the next row is computed


def plan_render(archive, scene: Scene = Scene(), *, region_mm=None, scale: int = 1, window=None) -> Render:
    """Check everything and plan a render of ``archive`` (path or catalog name): nothing is read but the
    height's range (``shadow_halo``).

    ``region_mm`` is (x0, y0, x1, y1) in mm (``products.select_region``); ``scale`` N averages the rendered
    linear XYZ over N x N px blocks (``products.area_mean``); ``window`` (rows, cols) px of painting per task,
    by default the reflectance's chunk rounded to a multiple of ``scale``.
    """
    from paintscan_dask.io.archive import open_archive, resolve
    from paintscan_dask.products import select_region

    scene = scene.checked()
    weights = cie.spectrum_xyz_weights(illuminant_power(scene.illuminant))
    if isinstance(scale, bool) or not isinstance(scale, int) or not 1 <= scale <= MAX_SCALE:
        raise PaintscanError(f"scale {scale!r}: give a whole number of pixels from 1 to {MAX_SCALE}")
    ds = open_archive(archive, chunks=None)
    needed = ["reflectance", "height"] + (["normal"] if scene.normals == "photometric" else [])
    missing = [name for name in needed if name not in ds]
    if missing:
        raise PaintscanError(f"{archive}: holds no {', '.join(missing)}; render needs {', '.join(needed)}")
    for name in needed:
        if ds[name].dims != DIMS[name]:
            raise PaintscanError(f"{archive}: {name} has dims {ds[name].dims}, not {DIMS[name]} (docs/archive.md)")
    if ds.reflectance.sizes["wavelength"] != WAVELENGTHS.size:
        raise PaintscanError(f"{archive}: reflectance has {ds.reflectance.sizes['wavelength']} wavelengths, "
                             f"not {WAVELENGTHS.size}")
    stores = {name: zarr.open_array(str(resolve(archive)), path=name, mode="r") for name in needed}
    part = select_region(ds, region_mm)
    origin = (int(np.searchsorted(ds.y.values, part.y.values[0])), int(np.searchsorted(ds.x.values, part.x.values[0])))
    size = (part.sizes["y"], part.sizes["x"])
    if window is None:
        chunks = ds.reflectance.encoding.get("preferred_chunks", {})
        window = tuple(chunks.get(dim, 512) for dim in ("y", "x"))
    window = tuple(scale * max(1, round(int(w) / scale)) for w in window)
    pitch_mm = float(ds.attrs["pixel_pitch_mm"])
    halo, relief = (0, 0.0)
    if scene.shadows:
        halo, relief = shadow_halo(open_archive(archive).height.data, pitch_mm=pitch_mm,
                                   incidence_deg=scene.incidence_deg)
    return Render(ds, stores, scene, weights, origin, size, window, scale, halo, relief, pitch_mm)


def render(archive, out, scene: Scene = Scene(), *, region_mm=None, scale: int = 1, window=None) -> dict:
    """Render ``archive`` into the image file ``out`` (16-bit TIFF for .tif/.tiff, 8-bit PNG for .png).

    Parameters as ``plan_render``. Returns what was done: ``shape``, ``halo_px``, ``relief_um``, ``seconds``.
    """
    from paintscan_dask.exports.png import FILTER_SUB, write_png
    from paintscan_dask.io.tiff_from_strips import code_strips, write_tiff16

    out = Path(out)
    kind = FORMATS.get(out.suffix.lower())
    if kind is None:
        raise PaintscanError(f"{out}: give an output ending in {', '.join(FORMATS)}")
    if not out.parent.is_dir():
        raise PaintscanError(f"{out}: the folder {out.parent} does not exist")
    start = time.perf_counter()
    plan = plan_render(archive, scene, region_mm=region_mm, scale=scale, window=window)
    size_mm, description = plan.pitch_mm * plan.scale, json.dumps(plan.description())
    partial = out.with_name(out.name + ".part")  # a render stopped half way leaves no image that looks whole
    try:
        if kind == "tiff16":
            write_tiff16(partial, plan.shape, plan.strips(), pixel_size_mm=size_mm, description=description)
        else:
            write_png(partial, code_strips(plan.strips(), np.uint8), height=plan.shape[0],
                      width=plan.shape[1], pixel_size_mm=size_mm, dtype=np.uint8, filter_type=FILTER_SUB,
                      text={"Software": f"paintscan {__version__}", "Comment": description})
        partial.replace(out)
    finally:
        partial.unlink(missing_ok=True)
    return {"shape": plan.shape, "halo_px": plan.halo, "relief_um": plan.relief_um,
            "seconds": time.perf_counter() - start}
