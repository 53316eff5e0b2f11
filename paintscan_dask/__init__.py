"""paintscan: surface properties of paintings from a six-band flatbed scanner."""

from importlib.metadata import PackageNotFoundError, version

from paintscan_dask import accessor as _accessor  # registers ds.paintscan (xarray's accessor convention)
from paintscan_dask.errors import ArchiveError, PaintscanError, ScanSetError

try:
    __version__ = version("paintscan-dask")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"


def open_archive(name_or_path, **kwargs):
    """Open an archive by catalog name or path as an ``xarray.Dataset``; see ``archive.open_archive``."""
    from paintscan_dask.io.archive import open_archive as _open

    return _open(name_or_path, **kwargs)


__all__ = ["ArchiveError", "PaintscanError", "ScanSetError", "open_archive", "__version__"]
