# Every stage of the method at full resolution, one after the other: warp stores aligned (float16),
# which select, normals and reflectance then read. The default workflow (archive) computes the same
# in one pass (stage estimate) without storing aligned; this one is for inspecting the observations
# or rerunning a single stage with other parameters (docs/workflows.md).
description: every stage of the method at full resolution, storing aligned between them
stages:
  ingest:
    chunk: 512
  register: {}
  warp: {}
  select: {}
  normals: {}
  reflectance: {}
  height: {}
  pyramids: {}     # OME-Zarr pyramids of colour, albedo, normal map and height (docs/viewers.md)
