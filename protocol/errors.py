"""Errors that mean "the user gave us something wrong".

The command line catches :class:`UserError` and prints its message as one line
(``flysend: error: ...``) with exit status 2, never a traceback. Anything else
that escapes is a bug and keeps its traceback.
"""
from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: a file, a field, a flag. The message is one line."""


class ConfigError(UserError, ValueError):
    """A config value is missing, malformed or out of range."""


class MapFileError(UserError, ValueError):
    """A map file (ROS map_server YAML + image) is missing or malformed."""
