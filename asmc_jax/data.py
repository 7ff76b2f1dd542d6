"""The package's data, found through ``importlib.resources`` so that an installed wheel and an editable
checkout resolve the same names.

``asmc_jax.mjcf`` is the top-level ``mjcf/`` folder (robot models), ``asmc_jax.configs`` is
``tuning/configs/`` (the canonical tuning configs) and ``asmc_jax.gains`` is ``tuning/gains/`` (the
committed gains), mapped into the package by ``pyproject.toml``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

#: Where each data package lives in a source checkout (``pyproject.toml``'s package-dir), for a checkout
#: imported from ``sys.path`` without being installed (``PYTHONPATH=$PWD``, as on a machine without pip access).
CHECKOUT_FOLDERS = {"asmc_jax.mjcf": "mjcf", "asmc_jax.configs": "tuning/configs", "asmc_jax.gains": "tuning/gains"}


def _folder(package: str) -> Path:
    try:
        return Path(str(resources.files(package)))
    except ModuleNotFoundError:
        checkout = Path(__file__).resolve().parents[1] / CHECKOUT_FOLDERS[package]
        if checkout.is_dir():
            return checkout
        raise


def default_mjcf() -> Path:
    """The Serpent 1 model, ``mjcf/serpent1.xml``."""
    return _folder("asmc_jax.mjcf") / "serpent1.xml"


def _names(package: str) -> list[str]:
    return sorted(p.stem for p in _folder(package).glob("*.json"))


def config_names() -> list[str]:
    """Names of the canonical tuning configs (``tuning/configs/NAME.json``)."""
    return _names("asmc_jax.configs")


def gains_names() -> list[str]:
    """Names of the committed gains files (``tuning/gains/NAME.json``)."""
    return _names("asmc_jax.gains")


def config_path(name: str) -> Path:
    """The packaged config of that name (no ``.json``); the caller checks that it exists."""
    return _folder("asmc_jax.configs") / f"{name}.json"


def gains_path(name: str) -> Path:
    """The packaged gains file of that name (no ``.json``); the caller checks that it exists."""
    return _folder("asmc_jax.gains") / f"{name}.json"
