"""Notes and warnings of a command (a mission above its ceiling, buildings that took a default
height), said on stderr once the command has succeeded: a command refused for bad input says one
line, its error, and nothing else.

Outside a command (:func:`collecting` not open), a note is printed at once.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

_COLLECTED: list[list[str]] = []


def note(text: str) -> None:
    """Say ``text`` (one line, ``sinroute: note: ...`` or ``sinroute: warning: ...``) when the
    command succeeds, or now outside one."""
    if _COLLECTED:
        _COLLECTED[-1].append(text)
    else:
        print(text, file=sys.stderr)


@contextlib.contextmanager
def collecting() -> Iterator[list[str]]:
    """Collect the notes of the block; the caller prints them (:func:`say`) once it succeeded."""
    notes: list[str] = []
    _COLLECTED.append(notes)
    try:
        yield notes
    finally:
        _COLLECTED.remove(notes)


def say(notes: list[str]) -> None:
    """Print collected notes on stderr."""
    for text in notes:
        print(text, file=sys.stderr)
