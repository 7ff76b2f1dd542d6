"""Placeholder: re-exports the command from its old library module until it moves here."""

from asmc_jax.scenario.draw import COMMAND, DESCRIPTION, EXAMPLE, HELP, add_arguments, main  # noqa: F401
