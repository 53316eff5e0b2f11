# A fast first look at a painting: every stage of the method, on scans binned by area-averaging
# 4 x 4 px as they are ingested (16 times fewer pixels, so roughly 16 times less work and disk).
# The archive's pixel pitch is 4 times the scan set's (root attributes pixel_pitch_mm,
# scan_pixel_pitch_mm, bin); x and y stay in mm, heights in um, so laser and spectro points fall
# where they do at full resolution. Change the factor with --set ingest.bin=N (any whole N >= 1).
# Write it to its own archive: a full-resolution run cannot resume a quicklook archive.
description: every stage of the method on scans binned 4 x 4 px, for a fast first look
stages:
  ingest:
    chunk: 512         # rows and columns of a chunk of the binned raw
    bin: 4             # area mean of 4 x 4 scan pixels per archive pixel
  register: {}
  estimate: {}       # warp, select, normals and reflectance in one pass; aligned is not stored
  height: {}
  pyramids: {}     # OME-Zarr pyramids of colour, albedo, normal map and height (docs/viewers.md)
