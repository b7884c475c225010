"""Prefect flows, deployments and the ``mpc-factory`` CLI."""

from flows.environment import apply_defaults

# Before any flows module imports Prefect or Dask, which read their settings once.
apply_defaults()
