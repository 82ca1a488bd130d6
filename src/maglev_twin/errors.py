"""The errors a user's input can raise: one line each, naming the key, file or option.

Standard library only, so that the command line can catch them (and a Ctrl-C) from its
first line on, before numpy and the physics modules load.
"""

from __future__ import annotations


class ParameterError(ValueError):
    """A parameter or scenario value is invalid; the message names the key."""


class OutputError(Exception):
    """An output cannot be written; the message is "<path or option>: <problem>"."""


__all__ = ["OutputError", "ParameterError"]
