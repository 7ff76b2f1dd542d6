"""The command layer: one module per ``asmc`` command, the only code that parses argv or prints for a user.

Each module declares ``COMMAND`` (the name), ``HELP`` (one line), ``DESCRIPTION`` (a paragraph),
``EXAMPLE`` (one command line), ``add_arguments(parser)`` and ``main(args) -> int``; ``arguments`` holds
the argument groups they share and their conversion into the library's typed objects. The registry is
``asmc_jax.cli``. Imports run one way: cli -> commands -> the library.
"""
