"""Error type for bad input: a one-line message naming the field and the allowed range."""


class InputError(ValueError):
    """Bad input (a file, a config field, a value out of range), raised before anything is compiled.

    The command line prints the message as ``asmc: error: <message>`` and exits with code 2.
    """
