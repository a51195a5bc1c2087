"""Runs: the configuration, resource estimates, protocols, back-ends, the Dask driver and
cluster, and the run directory with its ``results.h5``."""
