"""Committed tuned gains with their provenance, shipped as the package data ``asmc_jax.gains``
(``--gains NAME`` wherever a command takes gains)."""
