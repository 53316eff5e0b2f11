"""The archive: one Zarr v3 store that plain ``xarray.open_zarr`` opens (docs/archive.md).

This module owns the archive's layout: how variables are declared (a
``compute=False`` template written by xarray, so that any xarray reads them
without this package), the codecs, the root attributes that record
provenance and which stages finished, and the catalog of named archives.
"""

from __future__ import annotations

import datetime
import fcntl
import json
import os
import warnings
from contextlib import contextmanager
from pathlib import Path

import numba
import numpy as np
import xarray as xr
import yaml
import zarr

from paintscan_dask.io.blockstore import compressors, reset_progress
from paintscan_dask.errors import ArchiveError
from paintscan_dask.runlog import LOG_FILE

ARCHIVE_FORMAT = "paintscan-archive/1"
REFLECTANCE_PACKING = {"dtype": "uint16", "scale_factor": 2.0 ** -15, "add_offset": -0.5, "_FillValue": 65535}
"""How ``reflectance`` is stored: CF-packed uint16, ``value = code * scale_factor + add_offset``, which
``xarray.open_zarr`` decodes by itself. Codes 0..65534 cover [-0.5, 1.49994] (estimates outside are
clipped), 65535 is NaN; the rounding is at most 2^-16 = 1.5e-5, against a reflectance RMSE of ~0.025. At
2048 px (seed 4242) it takes 97 bytes per pixel, against 170 as float32."""
REFLECTANCE_WAVELENGTHS_PER_CHUNK = 16
"""Wavelengths in a chunk of ``reflectance`` (a chunk is 16 x 512 x 512 px by default, 8 MiB of codes), so
that a point spectrum reads four small chunks and a band image a quarter of the cube. Measured on an 8192 px
archive, page cache dropped (``benchmarks/archive_queries.py``, docs/performance.md): point spectrum
0.079 s and 550 nm band image 4.0 s, against 0.102 s and 8.3 s with all 61 wavelengths in a chunk."""
STATUS_COMPLETE = "complete"
STATUS_INCOMPLETE = "incomplete"
LOCK_FILE = "paintscan.lock"
CATALOG_ENV = "PAINTSCAN_CATALOG"


@contextmanager
def _quiet():
    """Silence zarr's notes that consolidated metadata is not yet in the v3 spec and that
    the lock file and the run log are no Zarr nodes (both harmless)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
        for name in (LOCK_FILE, LOG_FILE):
            warnings.filterwarnings("ignore", message=f".*{name} is not recognized.*")
        yield


def reflectance_chunks(spatial) -> tuple[int, int, int]:
    """The Zarr chunk shape of ``reflectance`` (wavelength, y, x) for a (y, x) chunk shape."""
    return (REFLECTANCE_WAVELENGTHS_PER_CHUNK, *(int(n) for n in spatial))


REFLECTANCE_SD_DTYPE = np.float16
"""How ``reflectance_sd`` is stored: float16, a relative rounding of at most 2^-11 (0.05 %) over sd
from 0.001 to 0.3 (a scaled uint8 rounded the median sd at 550 nm, 0.002, by half of itself)."""
REFLECTANCE_SD_WAVELENGTHS = np.arange(400.0, 701.0, 25.0)
"""Wavelengths (nm) at which ``reflectance_sd`` is stored: it varies slowly with wavelength, so 13 of
the 61 (``xarray``'s ``interp`` gives the rest), 26 bytes per pixel."""


def pack_reflectance(values) -> np.ndarray:
    """Reflectance values -> their stored uint16 codes (``REFLECTANCE_PACKING``), in one compiled pass.

    ``code = clip(rint((value - add_offset) / scale_factor), 0, 65534)``, 65535 for NaN; equal to
    ``_pack_reflectance_numpy``, its tested reference, which takes 27 x as long (0.25 against 0.0094 s
    on 61 x 512 x 512 float32 values, its temporaries 128 MB each).
    """
    p = REFLECTANCE_PACKING
    values = np.ascontiguousarray(values)
    codes = np.empty(values.shape, np.uint16)
    _pack_codes(values.reshape(-1), float(p["add_offset"]), float(p["scale_factor"]), int(p["_FillValue"]),
                codes.reshape(-1))
    return codes


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _pack_codes(values, offset, scale, fill, codes):
    for i in range(values.size):
        value = values[i]
        if np.isnan(value):
            codes[i] = fill
        else:
            codes[i] = min(max(np.rint((np.float64(value) - offset) / scale), 0.0), fill - 1.0)


def _pack_reflectance_numpy(values) -> np.ndarray:
    p = REFLECTANCE_PACKING
    values = np.asarray(values, dtype=np.float64)
    codes = np.clip(np.round((values - p["add_offset"]) / p["scale_factor"]), 0, p["_FillValue"] - 1)
    return np.where(np.isnan(values), p["_FillValue"], codes).astype(np.uint16)


def unpack_reflectance(codes) -> np.ndarray:
    """Stored uint16 codes -> reflectance float32, NaN for the fill code; exactly what xarray decodes."""
    p = REFLECTANCE_PACKING
    codes = np.asarray(codes)
    values = codes.astype(np.float32) * np.float32(p["scale_factor"]) + np.float32(p["add_offset"])
    return np.where(codes == p["_FillValue"], np.float32(np.nan), values)


def declare(archive, template: xr.Dataset, chunks: dict[str, tuple], packing: dict | None = None) -> None:
    """Add the variables of ``template`` to the archive without computing them.

    ``template`` holds dask-backed data variables (never computed) and numpy
    coordinates (written now). ``chunks`` gives each variable's Zarr chunk
    shape. Variables already declared with the same shape keep their data and
    progress (a resumed run); others are declared afresh. Variables and coordinates already in the archive
    are given the template's attributes (``_restore_attrs``). The coordinates are
    written every time: a run killed while declaring may have left one
    declared but never filled (it would read as fill values), and they are
    small. ``packing`` maps a variable to its CF packing (e.g. ``REFLECTANCE_PACKING``): the stage then
    writes the codes.
    """
    archive = Path(archive)
    exists = (archive / "zarr.json").is_file()
    if exists:
        group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
        with _quiet():
            existing = {name: group[name].shape for name in group.array_keys()}
        keep = [n for n, v in template.data_vars.items() if existing.get(n) == v.shape]
        _restore_attrs(archive, template)
        template = template.drop_vars(keep)
        if not template.data_vars and not template.coords:
            return
        for name in template.data_vars:
            reset_progress(archive, name)
    coords = {name: {"compressors": compressors()} for name in template.coords}
    packing = packing or {}
    encoding = {name: {"chunks": chunks[name], "compressors": compressors(), **packing.get(name, {})}
                for name in template.data_vars}
    for name in packing:
        if name in encoding:
            encoding[name]["fill_value"] = packing[name]["_FillValue"]
    encoding.update(_new_only(archive, coords) if exists else coords)
    if exists:
        template = template.assign_attrs(read_attrs(archive))  # to_zarr(mode="a") replaces root attrs
    with _quiet():
        template.to_zarr(archive, mode="a" if exists else "w-", compute=False, zarr_format=3,
                         encoding=encoding, consolidated=True, write_empty_chunks=True)


def forget(archive, names) -> None:
    """Delete variables and their progress markers, so that a stage run afresh declares them anew.

    The markers go first: killed halfway, no block of a half-deleted variable counts as written.
    """
    for name in names:
        reset_progress(archive, name)
    group = zarr.open_group(str(archive), mode="r+", use_consolidated=False)
    for name in names:
        if name in group:
            del group[name]
    with _quiet():
        zarr.consolidate_metadata(str(archive))


def write_variables(archive, dataset: xr.Dataset) -> None:
    """Write small, in-memory variables (metadata tables) into the archive at once."""
    _restore_attrs(archive, dataset)
    dataset = dataset.assign_attrs(read_attrs(archive))  # to_zarr(mode="a") replaces root attrs
    encoding = {name: {"compressors": compressors()} for name in dataset.variables}
    with _quiet():
        dataset.to_zarr(archive, mode="a", zarr_format=3, consolidated=True, write_empty_chunks=True,
                        encoding=_new_only(archive, encoding))


def _restore_attrs(archive, dataset: xr.Dataset) -> None:
    """Give the variables of ``dataset`` that the archive already holds their attributes: xarray creates
    an array and writes its attributes in two steps, and it leaves the attributes of an existing array
    alone, so a run killed between the two steps would leave them empty for good."""
    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    with _quiet():
        existing = set(group.array_keys())
    for name in dataset.variables:
        if name not in existing:
            continue
        want = jsonable(dataset[name].attrs)
        if any(group[name].attrs.get(k) != v for k, v in want.items()):
            zarr.open_array(str(archive), path=name, mode="r+").attrs.update(want)


def _new_only(archive, encoding: dict) -> dict:
    """The encodings of variables the archive does not hold yet (xarray refuses one for an existing variable)."""
    group = zarr.open_group(str(archive), mode="r", use_consolidated=False)
    with _quiet():
        existing = set(group.array_keys())
    return {name: value for name, value in encoding.items() if name not in existing}


def read_attrs(archive) -> dict:
    return dict(zarr.open_group(str(archive), mode="r", use_consolidated=False).attrs)


def members(archive) -> list[str]:
    """Names of the arrays and groups in the archive's root group."""
    with _quiet():
        return list(zarr.open_group(str(archive), mode="r", use_consolidated=False).keys())


def jsonable(attrs: dict) -> dict:
    """``attrs`` as plain JSON types (numpy scalars and arrays, tuples and paths converted)."""
    return json.loads(json.dumps(attrs, default=_jsonable))


def update_attrs(archive, **attrs) -> None:
    """Set root attributes (JSON-serialisable) and refresh the consolidated metadata."""
    group = zarr.open_group(str(archive), mode="r+", use_consolidated=False)
    group.attrs.update(jsonable(attrs))
    with _quiet():
        zarr.consolidate_metadata(str(archive))


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (np.ndarray, tuple)):
        return list(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot store {type(value).__name__} in archive attributes")


def now_iso() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


@contextmanager
def locked(archive):
    """Hold the archive's lock for the duration of a run; refuse a second run at once.

    The lock is an ``flock`` on a file inside the archive, so the kernel drops
    it when the holder dies, even by kill -9.
    """
    archive = Path(archive)
    archive.mkdir(parents=True, exist_ok=True)
    handle = open(archive / LOCK_FILE, "a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise ArchiveError(f"{archive}: another paintscan run ({holder}) is writing this archive; "
                               "wait for it to finish") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} on {os.uname().nodename}")
        handle.flush()
        yield archive
    finally:
        handle.close()


def find_catalog(catalog=None) -> Path | None:
    """The catalog file: ``catalog``, else ``$PAINTSCAN_CATALOG``, else ``./catalog.yaml``."""
    for candidate in (catalog, os.environ.get(CATALOG_ENV), "catalog.yaml"):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


def catalog_entry(name: str, catalog=None) -> dict:
    """A catalog entry with its paths resolved against the catalog's folder."""
    path = find_catalog(catalog)
    if path is None:
        raise ArchiveError(f"{name}: no such archive, and no catalog.yaml here or in ${CATALOG_ENV}")
    try:
        entries = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ArchiveError(f"{path}: malformed YAML ({exc})") from None
    if name not in entries:
        raise ArchiveError(f"{path}: no entry named {name!r}; entries: {', '.join(sorted(entries))}")
    entry = dict(entries[name])
    for key in ("scanset", "archive"):
        if key in entry:
            entry[key] = (path.parent / entry[key]).resolve()
    return entry


def resolve(name_or_path, catalog=None) -> Path:
    """The archive a path or a catalog name means: a Zarr store, or anything written as a path (with a
    separator or ending in ``.zarr``), is taken as it is; any other name is looked up in the catalog, so a
    folder of the same name that is no store (the demo's ``./demo``) does not hide the entry."""
    path, text = Path(name_or_path), str(name_or_path)
    if (path / "zarr.json").is_file() or os.sep in text or text.endswith(".zarr"):
        return path
    try:
        entry = catalog_entry(text, catalog)
    except ArchiveError as exc:
        if path.exists():
            raise ArchiveError(f"{path}: not an archive (no zarr.json in it), and {exc}") from None
        raise
    if "archive" not in entry:
        raise ArchiveError(f"{name_or_path}: the catalog entry names no archive")
    return entry["archive"]


def open_archive(name_or_path, *, catalog=None, allow_incomplete: bool = False, **kwargs) -> xr.Dataset:
    """Open an archive as a lazy ``xarray.Dataset``.

    Parameters
    ----------
    name_or_path : str or path
        A path to the Zarr store, or the name of an entry of ``catalog.yaml``.
    allow_incomplete : bool
        Open an archive whose run has not finished (its unfinished variables
        read as fill values); refused by default.
    **kwargs
        Passed to ``xarray.open_zarr``.

    Examples
    --------
    >>> ds = open_archive("demo")                                # doctest: +SKIP
    >>> ds.raw.sel(direction=45, lamp="blue", channel="G")       # doctest: +SKIP
    """
    path = resolve(name_or_path, catalog)
    if not (path / "zarr.json").is_file():
        raise ArchiveError(f"{path}: no such archive")
    attrs = read_attrs(path)
    if attrs.get("paintscan_format") != ARCHIVE_FORMAT:
        raise ArchiveError(f"{path}: not a paintscan archive")
    if attrs.get("paintscan_status") != STATUS_COMPLETE and not allow_incomplete:
        unfinished = [s for s, rec in attrs.get("paintscan_stages", {}).items() if rec.get("status") != "complete"]
        detail = f" (unfinished: {', '.join(unfinished)})" if unfinished else ""
        raise ArchiveError(f"{path}: the run that writes this archive has not finished{detail}; "
                           "rerun `paintscan run` to complete it")
    with _quiet():
        return xr.open_zarr(path, **kwargs)
