# Named scan sets and archives; paths are relative to this file.
# paintscan_dask.open_archive("demo") resolves a name through this catalog
# (./catalog.yaml, or the file named by $PAINTSCAN_CATALOG).
demo:
  description: the built-in simulated painting that `paintscan demo` writes into ./demo
  scanset: demo/scanset
  archive: demo/archive.zarr
