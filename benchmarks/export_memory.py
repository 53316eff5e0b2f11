"""Peak memory and CPU time of every `paintscan export` of an archive (run by hand).

Runs each export as its own `paintscan export` process under GNU time (`/usr/bin/time -v`) and prints
its peak resident set size, user + system CPU seconds (wall time means little on a shared machine) and
the size of the file written. Extra arguments go to every export (e.g. `--region 0,0,21.6,21.6`, to
compare a painting with a part of it read from the same chunks). With ``--trace``, instead: the resident
memory after each tile of the reflectance, computed as the TIFF export computes them, to see whether it
levels off.

    python benchmarks/export_memory.py ARCHIVE OUTDIR [-- EXTRA ARGS]
    python benchmarks/export_memory.py ARCHIVE OUTDIR --trace
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

EXPORTS = [("normals", "normals.png", []), ("normals", "normals.tif", []), ("height", "height.tif", []),
           ("colour", "colour.tif", []), ("mesh", "mesh.ply", ["--vertex-colour"]),
           ("reflectance", "reflectance.tif", []), ("reflectance", "reflectance.hdr", []),
           ("colour", "colour-scale4.tif", ["--scale", "4"])]


def measure(archive, what, path: Path, options) -> dict:
    command = ["/usr/bin/time", "-v", sys.executable, "-m", "paintscan_dask.cli", "-q", "export", str(archive),
               what, "-o", str(path), *options]
    report = subprocess.run(command, capture_output=True, text=True, check=True).stderr

    def field(name):
        return float(re.search(rf"{re.escape(name)}: ([\d.]+)", report).group(1))

    written = path.with_suffix(".img") if path.suffix == ".hdr" else path
    return {"peak_mib": field("Maximum resident set size (kbytes)") / 1024,
            "cpu_s": field("User time (seconds)") + field("System time (seconds)"),
            "file_mib": written.stat().st_size / 2 ** 20}


def trace(archive) -> list[int]:
    """Resident MiB after each reflectance tile (the tile freed), in the order the TIFF export takes them."""
    from paintscan_dask.exports import blocks, layers
    from paintscan_dask.io.archive import open_archive

    cube = layers.reflectance(open_archive(archive)).data
    resident = []
    for tile in blocks.tiles(cube, blocks.tile_side(cube)):
        del tile
        with open("/proc/self/statm") as statm:
            resident.append(int(statm.read().split()[1]) * 4096 // 2 ** 20)
    return resident


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    archive, out, extra = argv[0], Path(argv[1]), [a for a in argv[2:] if a != "--"]
    if extra == ["--trace"]:
        print("resident MiB after each tile:", ", ".join(map(str, trace(archive))))
        return
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'export':<36} {'peak MiB':>9} {'CPU s':>7} {'file MiB':>9}")
    for what, name, options in EXPORTS:
        result = measure(archive, what, out / name, options + extra)
        label = f"{what} {name} {' '.join(options)}"
        print(f"{label:<36} {result['peak_mib']:9.0f} {result['cpu_s']:7.1f} {result['file_mib']:9.1f}")


if __name__ == "__main__":
    main()
