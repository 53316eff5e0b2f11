"""A synthetic six-band scan set with ground truth: a procedural painting, scanned physically.

``simulate_scanset`` writes a folder that follows the scan-set contract
(docs/scanset.md) plus ``truth.zarr``: the true height, normals, paint map,
paint spectra, poses and the shadow / highlight / saturation masks of every scan.
"""

from paintscan_dask.simulate.writer import GEOMETRIES, simulate_scanset

__all__ = ["GEOMETRIES", "simulate_scanset"]
