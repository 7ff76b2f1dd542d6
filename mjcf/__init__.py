"""Robot models (MJCF), shipped as the package data ``asmc_jax.mjcf`` (``asmc_jax.data.default_mjcf``)."""
