"""Pure numpy kernels of the method: arrays in, arrays out, one tile at a time (no dask, zarr or xarray).

The compiled (numba) versions run with ``error_model="numpy"``: ``x / 0`` gives inf or nan, as in
their NumPy references, instead of raising (a 4-direction painting's black pixels once stopped the
selection with ``ZeroDivisionError``).
"""
