"""The one exception hierarchy of sinroute.

Every error a user can cause (a bad file, an unknown key, a value out of range) is an
:class:`InputError`; its message names the file, the key or the value and what is allowed.
The command line prints the message on one line and exits with status 2.
"""

from __future__ import annotations

import math
import numbers


def is_finite_number(value) -> bool:
    """Whether ``value`` is a real, finite number (Python or numpy; a bool is not one): the check
    every number a user hands in passes before its range is checked."""
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float (10 ** 400)
        return False


class SinrouteError(Exception):
    """Base class of every error sinroute raises on purpose."""


class InputError(SinrouteError, ValueError):
    """Bad input: a malformed or missing file, an unknown key, a value out of range.

    Parameters
    ----------
    message : str
        What is wrong and what is allowed.
    source : str, optional
        The file (or option) the bad input came from; prefixed to the message.
    key : str, optional
        The key or field inside ``source``; printed after it.
    """

    def __init__(self, message: str, *, source: str | None = None, key: str | None = None):
        self.source = None if source is None else str(source)
        self.key = key
        where = ": ".join(part for part in (self.source, key) if part)
        super().__init__(f"{where}: {message}" if where else message)


class NotSupportedError(SinrouteError):
    """A valid request for something this version does not do yet."""


def short_repr(value, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for messages that quote a bad value from a file."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
