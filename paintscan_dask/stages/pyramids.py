"""Stage ``pyramids``: OME-Zarr (NGFF 0.5) multiscale pyramids of the viewable products, in the archive.

Four images, each a group of the archive's own store (``io.ngff``), so one store stays one painting
and ``paintscan verify`` reads them with the rest:

- ``ome/colour``: sRGB under D65 (``products.colour``), (c, y, x), ``colour_dtype`` codes;
- ``ome/albedo``: ``albedo``, (y, x) float32;
- ``ome/normal_map``: ``products.normal_map`` ``(n + 1) / 2``, y down (or up with ``normal_y_up``),
  (c, y, x), ``normal_map_dtype`` codes;
- ``ome/height``: ``height``, (y, x) float32, um.

Integer codes keep 0 for "no data" (NaN in the archive): a value v in [0, 1] is stored as
``1 + rint(v (2^b - 2))``, so ``v = (code - 1) / (2^b - 2)``, the CF packing the group's ``paintscan``
attribute records. Level 0 is the product; level k is the NaN-aware 2 x 2 px area mean
(``products.area_mean``) of level k - 1 as stored, computed on the codes (the encoding is affine,
so that is the mean of the values) and rounded half to even; a block without data stays 0 or NaN.
Levels halve until the image fits in one ``chunk`` x ``chunk`` px chunk.

Memory: every task holds one output chunk's input, a 2 ``chunk`` x 2 ``chunk`` px block of the
level before (float64, 3 channels: 25 MiB at 512 px), or for level 0 one archive chunk of the
product's source; no level is ever whole in memory. The largest is the colour's level 0:
``products.colour`` on one 512 px chunk of ``reflectance`` (61 bands) holds about 0.4 GiB, and with 2
threads the stage peaked at 1.1 GiB RSS at 2048 px, 0.88 GiB on 4 chunks of it (docs/viewers.md). Each
level is written block by block with completion markers (``io.blockstore``), from the stored level
before, so a killed stage resumes.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, NamedTuple

import dask.array as da
import numpy as np
import xarray as xr
import zarr

from paintscan_dask import __version__, products
from paintscan_dask.errors import ArchiveError
from paintscan_dask.io import ngff
from paintscan_dask.io.archive import _quiet
from paintscan_dask.io.blockstore import store_blocks
from paintscan_dask.parameters import Choice, Flag, Integer
from paintscan_dask.stages.observations import is_stored

if TYPE_CHECKING:
    from collections.abc import Iterator

GROUP = "ome"
PRODUCTS = ("colour", "albedo", "normal_map", "height")
OUTPUTS = tuple(f"{GROUP}/{name}" for name in PRODUCTS)
INPUTS = ("reflectance", "albedo", "normal", "height")
NO_DATA = 0
DEFAULT_CHUNK = 512
"""Chunk side (px) of every level, the archive's own: a viewer's 1024 px window of level 0 read in 94 ms
(the four images) against 203 ms in 256 px chunks and 208 ms in 1024 px ones, at 2048 px
(``benchmarks/pyramids.py``)."""
CODE_DTYPES = ("uint8", "uint16")
DOWNSCALING_METADATA = {"description": "level k: the NaN-aware mean of 2 x 2 px blocks of level k - 1 (a block at "
                                       "an odd far edge: of the pixels it has)",
                        "method": "paintscan_dask.products.area_mean", "version": __version__}

PARAMETERS = {"chunk": Integer(minimum=16, maximum=4096), "colour_dtype": Choice(*CODE_DTYPES),
              "normal_map_dtype": Choice(*CODE_DTYPES), "normal_y_up": Flag()}


def run(scanset, archive, *, progress=None, chunk: int = DEFAULT_CHUNK, colour_dtype: str = "uint8",
        normal_map_dtype: str = "uint8", normal_y_up: bool = False) -> None:
    """Stage ``pyramids``: the groups ``ome/colour``, ``ome/albedo``, ``ome/normal_map``, ``ome/height``."""
    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    missing = [name for name in INPUTS if not is_stored(group, name)]
    if missing:
        raise ArchiveError(f"{archive}: {', '.join(missing)} missing or unfinished; run the stages that write "
                           "them first")
    with _quiet():
        ds = xr.open_zarr(archive, consolidated=False)
    pitch = float(group.attrs["pixel_pitch_mm"])
    origin = (float(ds.y[0]), float(ds.x[0]))
    for product in level_zero(ds, colour_dtype=colour_dtype, normal_map_dtype=normal_map_dtype,
                              normal_y_up=normal_y_up):
        write_pyramid(archive, product, pitch_mm=pitch, origin_mm=origin, chunk=chunk, progress=progress)


def encode(values, dtype) -> np.ndarray:
    """Values in [0, 1] (clipped) -> codes ``1 + rint(v (max - 1))`` of the unsigned ``dtype``; NaN -> 0.

    >>> encode(np.array([0.0, 0.5, 1.0, np.nan]), "uint8")
    array([  1, 128, 255,   0], dtype=uint8)
    """
    top = np.iinfo(dtype).max
    values = np.asarray(values, dtype=np.float64)
    codes = 1 + np.rint(np.clip(values, 0.0, 1.0) * (top - 1))
    return np.where(np.isnan(values), NO_DATA, codes).astype(dtype)


def packing(dtype) -> dict:
    """The CF packing of ``encode``'s codes: ``value = code * scale_factor + add_offset``, 0 for no data."""
    step = 1.0 / (np.iinfo(dtype).max - 1)
    return {"dtype": str(np.dtype(dtype)), "scale_factor": step, "add_offset": -step, "_FillValue": NO_DATA}


def _channels_first(data: xr.DataArray, dtype) -> da.Array:
    """A (y, x, channel) float product as (channel, y, x) codes, lazily."""
    values = data.transpose(data.dims[2], "y", "x").data
    return da.map_blocks(encode, values, np.dtype(dtype), dtype=np.dtype(dtype))


class Product(NamedTuple):
    """One image: its group name, level 0 (dask, (c,) y, x), the group's ``paintscan`` attributes, and
    per channel a label and a display colour (NGFF ``omero``)."""

    name: str
    level0: da.Array
    attrs: dict
    labels: tuple
    colors: tuple = ("FFFFFF",)


RGB = ("FF0000", "00FF00", "0000FF")


def level_zero(ds, *, colour_dtype: str, normal_map_dtype: str, normal_y_up: bool) -> Iterator[Product]:
    """Each image of ``PRODUCTS``, lazily, from the archive opened as ``ds``."""
    y = "up" if normal_y_up else "down"
    colour = products.colour(ds, illuminant="D65", space="sRGB")
    normal_map = products.normal_map(ds, y_up=normal_y_up)
    yield Product("colour", _channels_first(colour, colour_dtype), {
        "long_name": "sRGB (gamma-encoded) of the reflectance under D65", "units": "1", "source": "reflectance",
        "encoding": packing(colour_dtype)}, ("R", "G", "B"), RGB)
    yield Product("albedo", ds.albedo.data, {"long_name": ds.albedo.attrs.get("long_name", "albedo"), "units": "1",
                                             "source": "albedo"}, ("albedo",))
    yield Product("normal_map", _channels_first(normal_map, normal_map_dtype), {
        "long_name": f"normal map (n + 1) / 2, x right, y {y}, z toward the viewer", "units": "1",
        "source": "normal", "y_axis": y, "encoding": packing(normal_map_dtype)}, ("nx", f"ny ({y})", "nz"), RGB)
    yield Product("height", ds.height.data, {"long_name": "surface height toward the sensor", "units": "um",
                                             "source": "height"}, ("height",))


def halve(block: np.ndarray) -> np.ndarray:
    """The NaN-aware 2 x 2 px area mean (``products.area_mean``) of a (c,) y, x block, in its dtype.

    Integer codes: ``NO_DATA`` is no data, the mean of the others rounded half to even. Floats:
    NaN is no data, the mean taken in float64 and rounded to the block's dtype.

    >>> halve(np.array([[1, 2], [0, 0]], dtype=np.uint8))
    array([[2]], dtype=uint8)
    """
    values = block.astype(np.float64)
    coded = block.dtype.kind == "u"
    if coded:
        values[block == NO_DATA] = np.nan
    mean = products.area_mean(xr.DataArray(values, dims=("c", "y", "x")[-block.ndim:]), 2).values
    if coded:
        return np.where(np.isnan(mean), NO_DATA, np.rint(mean)).astype(block.dtype)
    return mean.astype(block.dtype)


def _halved(previous: zarr.Array, chunk: int) -> da.Array:
    """The next level of ``previous``, lazily: each ``chunk`` px output block from a 2 ``chunk`` px input one."""
    lead = previous.shape[:-2]
    source = da.from_zarr(previous, chunks=lead + (2 * chunk, 2 * chunk))
    halved = tuple(tuple(-(-s // 2) for s in sizes) for sizes in source.chunks[-2:])
    return source.map_blocks(halve, chunks=source.chunks[:-2] + halved, dtype=previous.dtype)


def _omero(product: Product, coarsest: np.ndarray) -> dict:
    """Display hints (NGFF ``omero``): each channel's label, colour and window, for codes 0 to the
    largest one, for floats the 0.5-99.5 % range of the coarsest level ((c, y, x))."""
    if coarsest.dtype.kind == "u":
        top = float(np.iinfo(coarsest.dtype).max)
        windows = [(0.0, top)] * coarsest.shape[0]
    else:
        finite = coarsest[np.isfinite(coarsest)]
        windows = [tuple(float(v) for v in np.percentile(finite, [0.5, 99.5])) if finite.size else (0.0, 1.0)]
    return {"channels": [{"label": label, "color": color, "active": True,
                          "window": {"min": low, "max": high, "start": low, "end": high}}
                         for label, color, (low, high) in zip(product.labels, product.colors, windows)]}


def write_pyramid(archive, product: Product, *, pitch_mm: float, origin_mm, chunk: int, progress=None) -> int:
    """Write the image group ``ome/NAME`` of ``product``: level 0 and its halved levels, block by block,
    then its attributes (NGFF ``ome``, and the product's under ``paintscan``).

    Skips the blocks already marked written (a resumed stage). Returns the number of levels.
    """
    path, level0 = f"{GROUP}/{product.name}", product.level0
    channels = level0.shape[0] if level0.ndim == 3 else None
    shapes = ngff.level_shapes(level0.shape[-2:], chunk)
    ngff.declare_levels(archive, path, shapes, dtype=level0.dtype, chunk=chunk, channels=channels)
    group = zarr.open_group(str(archive), path=path, mode="r", use_consolidated=False)
    source = level0.rechunk(ngff.level_chunks(shapes[0], chunk, channels))
    with warnings.catch_warnings():  # set here, in the thread that computes: the filters are the process's
        warnings.filterwarnings("ignore", message="Mean of empty slice", category=RuntimeWarning)  # no data: NaN
        for level in range(len(shapes)):
            if level:
                source = _halved(group[str(level - 1)], chunk)
            store_blocks(source, archive, f"{path}/{level}", progress=progress)
    coarsest = group[str(len(shapes) - 1)][...]
    omero = _omero(product, coarsest if channels is not None else coarsest[None])
    ome = ngff.multiscales_attrs(product.name, shapes, pitch_mm=pitch_mm, origin_mm=origin_mm, channels=channels,
                                 metadata=DOWNSCALING_METADATA, omero=omero)
    ngff.set_attributes(archive, path, {"ome": ome, "paintscan": product.attrs})
    return len(shapes)
