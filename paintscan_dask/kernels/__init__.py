"""Pure numpy kernels of the method: arrays in, arrays out, one tile at a time (no dask, zarr or xarray)."""
