"""Declaring configuration keys next to the code that uses them.

Every stage owns a frozen dataclass of its parameters. Each field is declared with
:func:`param`, which records the default, the allowed range or choices and a one-line
help text. :mod:`companion.config` validates a TOML file against these declarations and
writes the commented default file from them, so the defaults live in one place.
"""

from __future__ import annotations

from dataclasses import field
from typing import Any


def param(
    default: Any,
    help: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[Any, ...] | None = None,
    shape: tuple[int, ...] | None = None,
) -> Any:
    """A dataclass field carrying its default, bounds (inclusive) and help text.

    ``shape`` is for list-valued keys (e.g. ``(4, 2)`` for the laser origins); ``lo``/``hi``
    then bound every element. A mutable default is wrapped in a factory.
    """
    meta = {"help": help, "lo": lo, "hi": hi, "choices": choices, "shape": shape}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: _copy(default), metadata=meta)
    return field(default=default, metadata=meta)


def _copy(value: Any) -> Any:
    if isinstance(value, list):
        return [_copy(v) for v in value]
    if isinstance(value, dict):
        return {k: _copy(v) for k, v in value.items()}
    return value
