"""Checks every configuration of a training run passes: numbers of their kind and range, choices among
the allowed ones, network sizes; a config read back from a run folder is as safe as one built here.
"""

from __future__ import annotations

import numpy as np

from infra.errors import InputError

#: Seeds are unsigned 32-bit integers (numpy's and torch's generators accept them all).
MAX_SEED = 2 ** 32 - 1


def check_fields(config, ranges: dict) -> None:
    """Raise the InputError naming the field when a field of the dataclass ``config`` is out of
    ``ranges[field] = (kind, low, high)``: kind ``int`` (an integer in [low, high]), ``float`` (a
    finite number in [low, high]), ``open`` (a finite number in (low, high]), or ``float_or_none``,
    ``int_or_none``, ``open_or_none`` (None, or as the kind named; None leaves the value to the
    map, :meth:`VectorAgent.adapt`). A config read back from ``config.json`` is thereby as safe as one
    built from checked command-line flags."""
    for name, (kind, low, high) in ranges.items():
        value = getattr(config, name)
        if kind.endswith("_or_none"):
            if value is None:
                continue
            kind = kind[: -len("_or_none")]
        is_int = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
        is_number = is_int or (isinstance(value, (float, np.floating)) and bool(np.isfinite(value)))
        if kind == "int":
            ok = is_int and low <= value <= high
        elif kind == "open":
            ok = is_number and low < value <= high
        else:
            ok = is_number and low <= value <= high
        if not ok:
            what = "an integer" if kind == "int" else "a number"
            low_text = f"> {low:g}" if kind == "open" else f">= {low:g}"
            raise InputError(f"must be {what} {low_text} and <= {high:g}, got {value!r}", key=name)


def check_choices(config, choices: dict) -> None:
    """Raise the InputError naming the field when a field of ``config`` is none of
    ``choices[field]`` (a tuple of names; None among them where the field may be left to the map)."""
    for name, allowed in choices.items():
        value = getattr(config, name)
        # by identity (None) or as strings: ``in`` would compare a numpy array given as a value elementwise
        if not any(value is option or (isinstance(value, str) and value == option) for option in allowed):
            names = ", ".join(option for option in allowed if option is not None)
            left = " (or null: from the map)" if None in allowed else ""
            raise InputError(f"must be one of {names}{left}, got {value!r}", key=name)


def check_hidden(hidden) -> tuple[int, ...]:
    """Hidden layer widths: 1 to 16 integers from 1 to 4096."""
    if isinstance(hidden, (list, tuple)) and 1 <= len(hidden) <= 16 and all(
            isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096 for h in hidden):
        return tuple(hidden)
    raise InputError(f"must be 1 to 16 layer widths from 1 to 4096, got {hidden!r}", key="hidden")
