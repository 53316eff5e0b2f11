"""Exports of an archive to files that other software reads: normal maps (16-bit PNG or TIFF), height
(float32 TIFF), colour (16-bit sRGB TIFF with its ICC profile), a PLY mesh and the reflectance cube
(multiband TIFF or ENVI); ``docs/exports.md`` says what each holds and which tools read it.

Every export is written piece by piece from the archive's dask arrays (the modules say what bounds the
memory) into a temporary file beside the target, renamed into place when complete.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

from paintscan_dask.errors import PaintscanError
from paintscan_dask.exports import layers
from paintscan_dask.exports.blocks import strips
from paintscan_dask.exports.envi import write_bsq, write_header
from paintscan_dask.exports.ply import write_ply_mesh
from paintscan_dask.exports.png import write_png
from paintscan_dask.exports.tiff import gdal_band_metadata, gdal_nodata_nan, srgb_icc_profile, write_tiff
from paintscan_dask.model import colour as cie
from paintscan_dask.parameters import check_choice

TIFF, PNG, PLY, ENVI = (".tif", ".tiff"), (".png",), (".ply",), (".hdr", ".img")
SUFFIXES = {"normals": PNG + TIFF, "height": TIFF, "colour": TIFF, "mesh": PLY, "reflectance": TIFF + ENVI}
"""The file suffixes each export is written as; the suffix of the file name chooses the format."""
OPTIONS = {"normals": {"y_up": False}, "height": {}, "colour": {"illuminant": cie.ILLUMINANT},
           "mesh": {"vertex_colour": False, "illuminant": cie.ILLUMINANT}, "reflectance": {}}
"""The keyword options of each export, with their defaults."""


def normals_convention(y_up: bool) -> str:
    """The normal-map convention in words, as the files record it."""
    return ("normal map: code = round((n + 1) / 2 * 65535) for each component, R = nx, G = ny, B = nz of "
            f"the unit surface normal; x right, y {'up' if y_up else 'down'} the image, z toward the viewer; "
            "(0, 0, 0) where there is no normal")


@contextmanager
def _replaced(*targets: Path):
    """Temporary paths beside ``targets``, renamed onto them if the block completes, removed if not."""
    for target in targets:
        if not target.parent.is_dir():
            raise PaintscanError(f"{target}: the folder {target.parent} does not exist")
    temporary = [target.with_name(f".{target.name}.part") for target in targets]
    try:
        yield temporary
        for part, target in zip(temporary, targets):
            os.replace(part, target)
    finally:
        for part in temporary:
            part.unlink(missing_ok=True)


def _normals(ds, path, region_mm, scale, *, y_up):
    codes = layers.normal_codes(ds, region_mm=region_mm, scale=scale, y_up=y_up)
    info = layers.description(ds, codes, what="normals", scale=scale, convention=normals_convention(y_up),
                              y_axis="up" if y_up else "down")
    size = layers.pixel_size_mm(ds, scale)
    with _replaced(path) as (part,):
        if path.suffix.lower() in PNG:
            write_png(part, (rows for _, rows in strips(codes.data)), height=codes.sizes["y"],
                      width=codes.sizes["x"], pixel_size_mm=size,
                      text={"Description": normals_convention(y_up), "Software": info["software"],
                            "Comment": json.dumps(info)})
        else:
            write_tiff(part, codes, metadata=info, pixel_size_mm=size, photometric="rgb")


def _height(ds, path, region_mm, scale):
    height = layers.height_um(ds, region_mm=region_mm, scale=scale)
    info = layers.description(ds, height, what="height", scale=scale, units="um",
                              meaning="surface height toward the viewer; NaN where unknown")
    with _replaced(path) as (part,):
        write_tiff(part, height, metadata=info, pixel_size_mm=layers.pixel_size_mm(ds, scale),
                   extratags=[gdal_nodata_nan()])


def _colour(ds, path, region_mm, scale, *, illuminant):
    codes = layers.colour_codes(ds, region_mm=region_mm, scale=scale, illuminant=illuminant)
    info = layers.description(ds, codes, what="colour", scale=scale, illuminant=illuminant,
                              colour_space="sRGB (IEC 61966-2-1), 16-bit; (0, 0, 0) where there is no reflectance")
    with _replaced(path) as (part,):
        write_tiff(part, codes, metadata=info, pixel_size_mm=layers.pixel_size_mm(ds, scale), photometric="rgb",
                   iccprofile=srgb_icc_profile())


def _mesh(ds, path, region_mm, scale, *, vertex_colour, illuminant):
    height = layers.height_um(ds, region_mm=region_mm, scale=scale)
    colour = (layers.colour_codes(ds, region_mm=region_mm, scale=scale, illuminant=illuminant, top=255)
              if vertex_colour else None)
    comments = [f"paintscan mesh of {ds.attrs.get('painting', '')}",
                f"pixel size {layers.pixel_size_mm(ds, scale):.9g} mm, scale {scale}",
                "x right, y up (minus the painting y), z toward the viewer, mm"]
    if vertex_colour:
        comments.append(f"vertex colour: 8-bit sRGB under {illuminant}")
    with _replaced(path) as (part,):
        write_ply_mesh(part, height, height.x.values, height.y.values, colour=colour, comments=comments)


def _reflectance(ds, path, region_mm, scale):
    cube = layers.reflectance(ds, region_mm=region_mm, scale=scale)
    wavelengths = [float(nm) for nm in cube.wavelength.values]
    info = layers.description(ds, cube, what="reflectance", scale=scale, units="1 (reflectance factor)",
                              wavelength_nm=wavelengths, missing="NaN")
    size = layers.pixel_size_mm(ds, scale)
    if path.suffix.lower() in TIFF:
        with _replaced(path) as (part,):
            write_tiff(part, cube, metadata=info, pixel_size_mm=size,
                       extratags=[gdal_nodata_nan(), gdal_band_metadata(wavelengths)])
        return
    header, data = path.with_suffix(".hdr"), path.with_suffix(".img")
    text = (f"paintscan reflectance factor of {info['painting']}; first pixel centre x {info['x0_mm']} mm, "
            f"y {info['y0_mm']} mm (x right, y down); scale {scale}; NaN where unknown")
    with _replaced(header, data) as (header_part, data_part):
        write_bsq(data_part, cube)
        write_header(header_part, lines=cube.sizes["y"], samples=cube.sizes["x"], bands=len(wavelengths),
                     fields={"description": text, "wavelength units": "Nanometers", "wavelength": wavelengths,
                             "band names": [f"{nm:g} nm" for nm in wavelengths], "data ignore value": "NaN",
                             "pixel size": [size / 1000.0, size / 1000.0, "units=Meters"]})


EXPORTS = {"normals": _normals, "height": _height, "colour": _colour, "mesh": _mesh, "reflectance": _reflectance}


def export(ds, what: str, path, *, region_mm=None, scale: int = 1, **options) -> Path:
    """Write one export of an archive to ``path``; the file's suffix chooses the format.

    Parameters
    ----------
    ds : xarray.Dataset
        An archive, as ``paintscan_dask.io.archive.open_archive`` opens it.
    what : {"normals", "height", "colour", "mesh", "reflectance"}
    path : str or path
        The file to write (``SUFFIXES`` lists each export's suffixes; ENVI writes ``.hdr`` and ``.img``
        beside each other, whichever is named).
    region_mm : (x0, y0, x1, y1), optional
        The pixels whose centres lie in this rectangle of the painting frame (mm); default all.
    scale : int
        Means over ``scale`` x ``scale`` px blocks (``products.area_mean``); 1 keeps every pixel.
    **options
        ``y_up`` (normals), ``illuminant`` (colour, mesh), ``vertex_colour`` (mesh); ``OPTIONS`` lists
        them with their defaults; any other is refused.

    Returns
    -------
    Path
        The file written (for ENVI, the header).
    """
    check_choice("export", what, tuple(EXPORTS))
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES[what]:
        raise PaintscanError(f"{path}: a {what} export is written as {' or '.join(SUFFIXES[what])}; "
                             "give a file name ending in one of them")
    unknown = sorted(set(options) - set(OPTIONS[what]))
    if unknown:
        allowed = ", ".join(OPTIONS[what]) or "none"
        raise PaintscanError(f"export {what}: option {', '.join(unknown)} does not apply (options: {allowed})")
    if isinstance(scale, bool) or int(scale) != scale or scale < 1:
        raise PaintscanError(f"scale {scale}: give a whole number of pixels, 1 or more")
    EXPORTS[what](ds, path, region_mm, int(scale), **{**OPTIONS[what], **options})
    return path.with_suffix(".hdr") if path.suffix.lower() in ENVI else path
