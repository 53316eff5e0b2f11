# The default workflow of `paintscan run`: every stage of the method, at full resolution.
# Stages run in the order listed; each maps its parameters (keyword arguments of the stage).
# Override one from the command line with --set STAGE.PARAM=VALUE.
description: every stage of the method at full resolution
stages:
  ingest:
    chunk: 512         # rows and columns of a chunk of raw (docs/performance.md)
  register: {}
  estimate: {}       # warp, select, normals and reflectance in one pass; aligned is not stored
  height: {}
  pyramids: {}     # OME-Zarr pyramids of colour, albedo, normal map and height (docs/viewers.md)
