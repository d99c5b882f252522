"""Errors that mean "the input is wrong" (the command line maps them to exit status 2)."""


class BadInput(ValueError):
    """Bad user input: a file, column, row, option or name that cannot be accepted.

    The message is one line that names what is wrong (file, column, row or option) and, where it
    helps, what is accepted.
    """
