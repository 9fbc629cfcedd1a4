"""Bounded display of a user's values in error messages.

An error message that shows what the user gave must stay one short line whatever the value is: a YAML alias bomb
is a list that ``repr`` would expand into gigabytes, and a 1 MB string would print as one. :func:`short_repr` is
the ``repr`` of messages; it never does more work than the characters it returns need.
"""

from __future__ import annotations

import reprlib
from typing import Any

#: the most characters of a user's value an error message shows
MESSAGE_VALUE_CHARS = 200
_INT_BITS_SHOWN = 256  # above this an integer is described, not printed: Python refuses to print > 4300 digits


class _BoundedRepr(reprlib.Repr):
    """``reprlib``'s bounded repr, with integers of any size (``repr`` of a 10**5000 raises ValueError)."""

    def __init__(self) -> None:
        super().__init__()
        # at most 6 items per container and 3 levels: the work is bounded by 6**3 items, not by the value's size
        self.maxlevel = 3
        self.maxlist = self.maxtuple = self.maxdict = self.maxset = self.maxfrozenset = self.maxdeque = 6
        self.maxarray = 6
        self.maxstring = self.maxother = MESSAGE_VALUE_CHARS
        self.maxlong = 60

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > _INT_BITS_SHOWN:
            return f"<an integer of {x.bit_length()} bits>"
        return super().repr_int(x, level)


_REPR = _BoundedRepr()


def shorten(text: str, limit: int = MESSAGE_VALUE_CHARS) -> str:
    """``text`` cut to at most ``limit`` characters, ending in ``...`` when cut.

    :param text: the text to show
    :param limit: the most characters returned (at least 4)
    """
    return text if len(text) <= limit else text[: limit - 3] + "..."


def short_repr(value: Any, limit: int = MESSAGE_VALUE_CHARS) -> str:
    """The ``repr`` of ``value`` for an error message: at most ``limit`` characters, and bounded work whatever the
    value holds (long containers and strings are elided with ``...``; short values read as ``repr`` gives them).

    :param value: the user's value
    :param limit: the most characters returned (at least 4)
    """
    return shorten(_REPR.repr(value), limit)
