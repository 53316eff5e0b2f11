"""The system evaluation of the paper: resolution from a slanted edge (ISO 12233 e-SFR) and lens distortion
from a checkerboard, measured on chart scans (docs/system.md).

``esfr`` and ``distortion`` hold the NumPy kernels and their drivers on a chart scan; ``system_rows``
measures both from the charts a scan set names, for Table 1.
"""

from paintscan_dask.system.distortion import CORNERS, measure_distortion
from paintscan_dask.system.esfr import PAPER_PICTURE_HEIGHT_MM, measure_resolution
from paintscan_dask.system.rows import system_rows

__all__ = ["CORNERS", "PAPER_PICTURE_HEIGHT_MM", "measure_distortion", "measure_resolution", "system_rows"]
