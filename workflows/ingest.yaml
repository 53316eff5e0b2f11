# Ingest only: the raw scans and calibration tables into an archive (what `paintscan ingest` runs).
# `paintscan run` on the same archive later goes on from there.
description: the scans and calibration tables of a scan set, as ingested
stages:
  ingest:
    chunk: 512
