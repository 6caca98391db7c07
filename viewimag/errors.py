"""Errors meant for the person at the command line (exit code 2, one line, no traceback)."""


class UserError(Exception):
    """Bad input: an unknown name, an invalid value, a file that is not what it should be."""


class RenderError(RuntimeError):
    """The renderer produced a broken frame (all-constant or noise) even after re-rendering."""
