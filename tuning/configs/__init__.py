"""Canonical tuning configs, shipped as the package data ``asmc_jax.configs`` (``asmc tune --config NAME``)."""
