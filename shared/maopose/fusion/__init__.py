"""Reconstruction core: cross-view association, multi-view triangulation, temporal filtering."""

TRIANGULATION_METHODS = ("dlt", "pairwise-median")  # here so that command-line parsers need not load the core
