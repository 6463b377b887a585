"""The one exception for input a user can fix (a scenario key, a command-line option, a file).

``cosim`` prints a :class:`UserError` as one line, ``cosim <command>: error: <key>: <message>
(got <value>)``, and exits 2. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import reprlib
from typing import Any

__all__ = ["UserError", "ScenarioError", "shorten", "short_repr"]

_NO_VALUE = object()

EXCERPT = 200  # characters of the user's input an error may quote (the value, a key)

# a repr that stops early in a large value (a list of thousands, a long string): bounded work
_repr = reprlib.Repr()
_repr.maxlevel, _repr.maxlist, _repr.maxtuple, _repr.maxdict, _repr.maxset = 3, 12, 12, 8, 8
_repr.maxstring = _repr.maxother = _repr.maxlong = EXCERPT


def shorten(text: str, limit: int = EXCERPT) -> str:
    """`text` cut to `limit` characters, the cut marked by an ellipsis: an error that quotes the
    user's input stays one readable line however large that input is."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def short_repr(value: Any, limit: int = EXCERPT) -> str:
    """The repr of `value`, at most `limit` characters."""
    try:
        return shorten(_repr.repr(value), limit)
    except ValueError:  # an int too long to print in decimal
        return f"<{type(value).__name__}>"


class UserError(ValueError):
    """Bad user input: the ``key`` at fault (a dotted scenario key, ``--option``, a path), what
    is wrong with it (``message``) and, when there is one, the offending ``value``.

    ``str()`` is ``"[<source>: ]<key>: <message> (got <value>)"``: ``source`` (the file the
    key was read from) only when given, ``<key>: `` left out when ``key`` is empty, `` (got
    ...)`` only when a value is given; the key and the value are cut to ``EXCERPT`` characters.
    ``text`` replaces that rendering where one error names several keys (a scenario file with
    several mistakes); ``key`` and ``value`` then describe the first. It is a ``ValueError``,
    so callers that expect one keep working."""

    def __init__(self, key: str, message: str, value: Any = _NO_VALUE, *,
                 source: str | None = None, text: str | None = None) -> None:
        self.key = key
        self.message = message
        self.value = None if value is _NO_VALUE else value
        self.has_value = value is not _NO_VALUE
        self.source = source
        self._text = text
        super().__init__(str(self))

    def __reduce__(self):  # keep the fields across pickling (sweep worker processes)
        return (_rebuild, (type(self), self.key, self.message, self.has_value, self.value,
                           self.source, self._text))

    def __str__(self) -> str:
        if self._text is not None:
            return self._text
        text = f"{shorten(self.key)}: {self.message}" if self.key else self.message
        if self.has_value:
            text = f"{text} (got {short_repr(self.value)})"
        return f"{self.source}: {text}" if self.source else text


class ScenarioError(UserError):
    """A scenario that cannot be used; it names the dotted key and the value (see UserError)."""


def _rebuild(cls, key, message, has_value, value, source, text):
    return cls(key, message, value if has_value else _NO_VALUE, source=source, text=text)
