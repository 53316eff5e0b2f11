"""Workflow files shipped with paintscan: `paintscan run --workflow NAME` finds them here."""
