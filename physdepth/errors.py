"""User-facing errors: one line naming the file or value and what is wrong."""
from __future__ import annotations


class UserError(Exception):
    """A problem with the user's input (file, value, option). The CLI prints it on one line and
    exits with code 2, without a traceback."""


class DataError(UserError):
    """A dataset file or split line is missing or malformed."""
