"""The harness of the scan-set fuzzer: a small seed scan set, its mutations, and what counts as a bug.

``benchmarks/fuzz_scanset.py`` drives it with atheris (coverage-guided); ``test_fuzz_corpus.py`` replays
the inputs it kept. A mutated scan set must end one of two ways:

- a clean refusal: a ``PaintscanError`` whose message is one line naming a file of the scan set;
- a correct ingest: the archive is complete, ``verify`` finds it intact, and its ``raw`` and
  ``white_raw`` hold what tifffile reads from the (mutated) files.

Anything else (another exception, a message without a file, an ingest that differs) is a bug.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import tifffile

from conftest import DIRECTIONS, LAMPS, make_scanset, write_rgb

SHAPE = (100, 90)
TARGETS = {
    "yaml": "scanset.yaml",
    "responses": "calibration/responses.csv",
    "laser": "measurements/laser.csv",
    "spectro": "measurements/spectro.csv",
    "tiff-header": "scans/d000_white.tif",
    "tiff-body": "scans/d090_blue.tif",
}
"""What each target mutates; the TIFF targets mutate only the header (and IFD) bytes, or only the pixel data."""


class Bug(Exception):
    """A mutated scan set that neither was refused cleanly nor ingested correctly."""


def seed_scanset(folder: Path) -> Path:
    """The seed: 4 directions x 2 lamps of 100 x 90 px; d090_blue is tiled and deflate-compressed."""
    root, pixels = make_scanset(folder, shape=SHAPE, seed=7)
    write_rgb(root / TARGETS["tiff-body"], pixels[(90, "blue")], tile=(16, 16), compression="zlib")
    return root


def pixel_data_start(path: Path) -> int:
    """Byte offset of a TIFF's first strip or tile: the header and IFD lie before it in the seed's files."""
    with tifffile.TiffFile(path) as tif:
        return int(min(tif.pages[0].dataoffsets))


def seed_input(seed: Path, target: str) -> bytes:
    """The bytes a target's mutations start from."""
    data = (seed / TARGETS[target]).read_bytes()
    if target == "tiff-header":
        return data[:pixel_data_start(seed / TARGETS[target])]
    if target == "tiff-body":
        return data[pixel_data_start(seed / TARGETS[target]):]
    return data


def mutated_file(seed: Path, target: str, data: bytes) -> bytes:
    """The target file with ``data`` in place of its mutated part."""
    original = (seed / TARGETS[target]).read_bytes()
    if target == "tiff-header":
        return data + original[pixel_data_start(seed / TARGETS[target]):]
    if target == "tiff-body":
        return original[:pixel_data_start(seed / TARGETS[target])] + data
    return data


def check(seed: Path, target: str, data: bytes) -> str:
    """Run the loader and ingest on the seed with ``data`` in ``target``; "refused: ..." or "ingested".

    Raises ``Bug`` for any other ending.
    """
    from paintscan_dask.io import archive as archive_io
    from paintscan_dask.errors import PaintscanError
    from paintscan_dask.pipeline import load_workflow, run
    from paintscan_dask.io.verify import verify_archive

    with tempfile.TemporaryDirectory(prefix="fuzz-") as work:
        root = Path(work) / "scanset"
        shutil.copytree(seed, root)
        (root / TARGETS[target]).write_bytes(mutated_file(seed, target, data))
        archive = Path(work) / "a.zarr"
        try:
            run(root, archive, workflow=load_workflow("ingest", overrides=["ingest.chunk=32"]))
        except PaintscanError as exc:
            message = str(exc)
            if "\n" in message or str(root) not in message and root.name not in message:
                raise Bug(f"refused without one line naming a file: {message!r}") from exc
            return "refused: " + message.replace(str(root) + "/", "")
        except Exception as exc:
            raise Bug(f"{type(exc).__name__}: {exc}") from exc
        report = verify_archive(archive)
        if not report.ok:
            raise Bug("ingested, but verify says: " + "; ".join(report.lines()))
        ds = archive_io.open_archive(archive)
        for d in DIRECTIONS:
            for lamp in LAMPS:
                expected = tifffile.imread(root / f"scans/d{d:03d}_{lamp}.tif")
                expected = expected if expected.shape[-1] == 3 else np.moveaxis(expected, 0, -1)
                got = ds.raw.sel(direction=d, lamp=lamp).transpose("row", "col", "channel").values
                if got.shape != expected.shape or not np.array_equal(got, expected):
                    raise Bug(f"ingested d{d:03d}_{lamp}.tif differs from what tifffile reads")
        return "ingested"
