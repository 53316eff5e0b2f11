"""``ds.paintscan``: queries of an archive opened with plain ``xarray.open_zarr``, in mm and nm.

Registered as an xarray Dataset accessor when ``paintscan_dask`` is imported (the xarray convention for
extensions, ``xarray.register_dataset_accessor``). Everything stays lazy until asked for: a point
spectrum reads the one chunk it lies in, a band image two wavelength planes, a profile the chunks along
its line.

Examples
--------
>>> import xarray as xr, paintscan_dask                                   # doctest: +SKIP
>>> ds = xr.open_zarr("demo/archive.zarr")                               # doctest: +SKIP
>>> ds.paintscan.spectrum(x_mm=40.0, y_mm=35.5, radius_mm=0.5).plot()    # doctest: +SKIP
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from paintscan_dask import products
from paintscan_dask.errors import PaintscanError
from paintscan_dask.evaluation.spectro import sample_discs
from paintscan_dask.model.colour import ILLUMINANT
from paintscan_dask.model.conventions import WAVELENGTHS

POINT_KINDS = ("spectro", "laser")
MAX_RENDER_PX = 4096 * 4096
"""The largest image ``render`` returns in memory (48 MiB of float32 sRGB); larger ones go to a file."""


@xr.register_dataset_accessor("paintscan")
class PaintscanAccessor:
    """Spectra and their sd, band images, colour, normal maps, height profiles and the measurement points."""

    def __init__(self, ds: xr.Dataset):
        self._ds = ds

    @property
    def pitch_mm(self) -> float:
        """The archive grid's pixel pitch in mm (``x = column * pitch``, ``y = row * pitch``)."""
        return float(self._ds.attrs["pixel_pitch_mm"])

    def _require(self, name: str) -> xr.DataArray:
        if name not in self._ds:
            raise PaintscanError(f"the archive has no {name!r} (its stage has not run)")
        return self._ds[name]

    def _check_inside(self, x_mm: float, y_mm: float) -> None:
        half = self.pitch_mm / 2
        x, y = self._ds.x.values, self._ds.y.values
        if not (x[0] - half <= x_mm <= x[-1] + half and y[0] - half <= y_mm <= y[-1] + half):
            raise PaintscanError(f"point ({x_mm}, {y_mm}) mm is outside the painting frame, which spans x "
                                 f"{x[0]:.3f}..{x[-1]:.3f} mm and y {y[0]:.3f}..{y[-1]:.3f} mm")

    def spectrum(self, x_mm: float, y_mm: float, radius_mm: float = 0.0) -> xr.DataArray:
        """The reflectance spectrum (wavelength) at a point: the mean of the pixels whose centres lie within
        ``radius_mm`` of it (a spectrophotometer's spot), at least half a pixel (so radius 0 is the nearest
        pixel, or the two or four a point exactly between them touches). NaN where there is no estimate."""
        reflectance = self._require("reflectance")
        self._check_inside(x_mm, y_mm)
        values = sample_discs(reflectance, [(x_mm, y_mm)], pitch_mm=self.pitch_mm, radius_mm=radius_mm)[0]
        return xr.DataArray(values, dims="wavelength", coords={"wavelength": reflectance.wavelength},
                            name="reflectance",
                            attrs={**reflectance.attrs, "x_mm": x_mm, "y_mm": y_mm, "radius_mm": radius_mm})

    def spectrum_sd(self, x_mm: float, y_mm: float, radius_mm: float = 0.0) -> xr.DataArray:
        """The sd of the reflectance estimate's error (wavelength) at a point, over the same pixels as
        ``spectrum``: ``reflectance_sd`` (stored every 25 nm) interpolated linearly to the 61 wavelengths."""
        sd = self._require("reflectance_sd")
        self._check_inside(x_mm, y_mm)
        values = sample_discs(sd, [(x_mm, y_mm)], pitch_mm=self.pitch_mm, radius_mm=radius_mm)[0]
        return xr.DataArray(np.interp(WAVELENGTHS, sd.sd_wavelength.values, values), dims="wavelength",
                            coords={"wavelength": WAVELENGTHS}, name="reflectance_sd",
                            attrs={**sd.attrs, "x_mm": x_mm, "y_mm": y_mm, "radius_mm": radius_mm})

    def band(self, nm: float) -> xr.DataArray:
        """The reflectance image (y, x) at ``nm``, linearly interpolated between the two nearest of the
        61 samples (400..700 nm every 5 nm); only those planes are read."""
        reflectance = self._require("reflectance")
        if not WAVELENGTHS[0] <= nm <= WAVELENGTHS[-1]:
            raise PaintscanError(f"wavelength {nm} nm is outside the archive's {WAVELENGTHS[0]:g}..{WAVELENGTHS[-1]:g} nm")
        upper = min(int(np.searchsorted(WAVELENGTHS, nm)), len(WAVELENGTHS) - 1)
        lower = max(upper - 1, 0) if WAVELENGTHS[upper] > nm else upper
        weight = 0.0 if upper == lower else (nm - WAVELENGTHS[lower]) / (WAVELENGTHS[upper] - WAVELENGTHS[lower])
        image = reflectance.isel(wavelength=lower, drop=True)
        if weight:
            image = (1 - weight) * image + weight * reflectance.isel(wavelength=upper, drop=True)
        image.attrs = {**reflectance.attrs, "long_name": f"reflectance at {nm:g} nm", "wavelength_nm": nm}
        return image.rename(f"reflectance_{nm:g}nm")

    def region(self, x0_mm: float, y0_mm: float, x1_mm: float, y1_mm: float) -> xr.Dataset:
        """The pixels of the archive whose centres lie in the rectangle (mm)."""
        return products.select_region(self._ds, (x0_mm, y0_mm, x1_mm, y1_mm))

    def extent(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) in mm of the largest rectangle that every direction covers."""
        return products.painting_extent(self._ds)

    def colour(self, illuminant: str = ILLUMINANT, space: str = "sRGB") -> xr.DataArray:
        """The colour (y, x, colour_channel) of the reflectance under a CIE illuminant, in ``space``
        (``products.COLOUR_SPACES``)."""
        self._require("reflectance")
        return products.colour(self._ds, illuminant=illuminant, space=space)

    def normal_map(self, y_up: bool = False) -> xr.DataArray:
        """The normals encoded as ``(n + 1) / 2`` (y, x, component); ``y_up`` for RTI viewers' convention."""
        self._require("normal")
        return products.normal_map(self._ds, y_up=y_up)

    def height_profile(self, start_mm, end_mm, step_mm: float | None = None) -> xr.DataArray:
        """The height (um) along the segment from ``start_mm = (x0, y0)`` to ``end_mm = (x1, y1)``, every
        ``step_mm`` (default one pixel pitch), bilinear between the four nearest pixels; only the chunks
        along the line are read. Coordinates: ``distance`` (mm from the start) and ``x``, ``y`` (mm)."""
        height = self._require("height")
        (x0, y0), (x1, y1) = start_mm, end_mm
        for x, y in (start_mm, end_mm):
            self._check_inside(x, y)
        step = step_mm or self.pitch_mm
        length = float(np.hypot(x1 - x0, y1 - y0))
        distance = np.linspace(0.0, length, max(int(round(length / step)), 1) + 1)
        t = distance / length if length else np.zeros_like(distance)
        values = self._bilinear(height, x0 + t * (x1 - x0), y0 + t * (y1 - y0))
        return xr.DataArray(values.astype(np.float32), dims="distance", name="height",
                            coords={"distance": ("distance", distance, {"units": "mm"}),
                                    "x": ("distance", x0 + t * (x1 - x0), {"units": "mm"}),
                                    "y": ("distance", y0 + t * (y1 - y0), {"units": "mm"})},
                            attrs=dict(height.attrs))

    def _bilinear(self, data: xr.DataArray, x_mm, y_mm) -> np.ndarray:
        """``data`` (y, x) at points in mm, bilinear between the four nearest pixels, in one read of the
        chunks they touch."""
        c = np.clip(np.asarray(x_mm, dtype=np.float64) / self.pitch_mm, 0, data.sizes["x"] - 1)
        r = np.clip(np.asarray(y_mm, dtype=np.float64) / self.pitch_mm, 0, data.sizes["y"] - 1)
        c0 = np.minimum(np.floor(c).astype(int), data.sizes["x"] - 2)
        r0 = np.minimum(np.floor(r).astype(int), data.sizes["y"] - 2)
        fc, fr = c - c0, r - r0
        rows = np.stack([r0, r0, r0 + 1, r0 + 1])
        cols = np.stack([c0, c0 + 1, c0, c0 + 1])
        corners = data.data.vindex[rows.ravel(), cols.ravel()].compute().reshape(4, -1)
        weights = np.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc])
        return (weights * corners).sum(axis=0)

    def points(self, kind: str = "spectro", radius_mm: float | None = None) -> xr.Dataset:
        """The measurement points as a small Dataset with a ``point`` coordinate (1, 2, ...).

        ``"spectro"``: x, y (mm), the ``measured`` spectrum and the archive's ``estimated`` one (the mean
        over the spot, ``radius_mm`` defaulting to the scan set's ``spot_radius_mm``); ``"laser"``: x, y,
        the ``measured`` height and the archive's ``estimated`` one at the point (bilinear), both in um.
        """
        if kind not in POINT_KINDS:
            raise PaintscanError(f"point kind {kind!r}: choose one of {', '.join(map(repr, POINT_KINDS))}")
        ds = self._ds
        x, y = self._require(f"{kind}_x").values, self._require(f"{kind}_y").values
        point = np.arange(1, len(x) + 1)
        coords = {"point": point, "x": ("point", x, {"units": "mm"}), "y": ("point", y, {"units": "mm"})}
        if kind == "spectro":
            measured = ds.spectro_reflectance
            radius = radius_mm if radius_mm is not None else float(measured.attrs.get("spot_radius_mm", 0.5))
            data = {"measured": (("point", "wavelength"), measured.values, measured.attrs)}
            if "reflectance" in ds:
                estimated = sample_discs(ds.reflectance, np.column_stack([x, y]), pitch_mm=self.pitch_mm,
                                         radius_mm=radius)
                data["estimated"] = (("point", "wavelength"), estimated, {**ds.reflectance.attrs,
                                                                         "spot_radius_mm": radius})
            coords["wavelength"] = ds.wavelength
        else:
            measured = ds.laser_height
            data = {"measured": ("point", measured.values, measured.attrs)}
            if "height" in ds:
                data["estimated"] = ("point", self._bilinear(ds.height, x, y), dict(ds.height.attrs))
        return xr.Dataset(data, coords=coords, attrs={"kind": kind})

    def _source(self) -> str:
        source = self._ds.encoding.get("source")
        if source is None:
            raise PaintscanError("this dataset was not opened from an archive (xarray.open_zarr(path)); "
                                 "render and export read the archive itself")
        return source

    def render(self, out=None, *, region_mm=None, scale: int = 1, **scene):
        """The painting relit (``paintscan_dask.render``; ``scene`` takes the fields of ``render.Scene``:
        ``illuminant``, ``azimuth_deg``, ``incidence_deg``, ``roughness``, ...). With ``out`` (.tif, .png) the
        image is written tile by tile and what was done is returned; without, the sRGB image (y, x, rgb)
        in [0, 1] is returned, for a region or scale that fits in memory (``MAX_RENDER_PX``)."""
        from paintscan_dask.render import Scene, plan_render, render

        scene = Scene(**scene)
        if out is not None:
            return render(self._source(), out, scene, region_mm=region_mm, scale=scale)
        plan = plan_render(self._source(), scene, region_mm=region_mm, scale=scale)
        if plan.shape[0] * plan.shape[1] > MAX_RENDER_PX:
            raise PaintscanError(f"a render of {plan.shape[0]} x {plan.shape[1]} px is too large to return; give "
                                 "a region_mm, a larger scale, or an out file")
        image = np.concatenate(list(plan.strips()), axis=0)
        r0, c0 = plan.origin
        pitch = plan.pitch_mm
        y = self._ds.y.values[r0:r0 + plan.size[0]][::scale] + pitch * (scale - 1) / 2
        x = self._ds.x.values[c0:c0 + plan.size[1]][::scale] + pitch * (scale - 1) / 2
        return xr.DataArray(image, dims=("y", "x", "rgb_channel"),
                            coords={"y": y[:image.shape[0]], "x": x[:image.shape[1]], "rgb_channel": ["R", "G", "B"]},
                            name="render", attrs={"long_name": "sRGB render", "units": "1", **plan.description()["scene"]})

    def export(self, what: str, path, **options):
        """Write one export (``paintscan_dask.exports.export``: normals, height, colour, mesh, reflectance)."""
        from paintscan_dask.exports import export

        return export(self._ds, what, path, **options)
