"""The one error type of a value out of range, shared by the typed objects and the command lines.

Its message is ``<name>=<value>: <what is allowed>``. A class checks its own arguments and names
them as its parameters; a command line that builds it re-raises with its key's prefix
(``ConfigError(f"model.{e}")``), so a range is written once and every caller names it the same.
"""

from __future__ import annotations

import math
from typing import NoReturn


class ConfigError(ValueError):
    """A value that is out of range; the message is ``<name>=<value>: <allowed>``."""


def is_int(v) -> bool:
    """An int that is not a bool (True is an int to Python, not a count to a user)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v) -> bool:
    """A finite int or float that is not a bool."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def fail(name: str, value, allowed: str) -> NoReturn:
    raise ConfigError(f"{name}={value!r}: {allowed}")


def need(ok: bool, name: str, value, allowed: str) -> None:
    if not ok:
        fail(name, value, allowed)


__all__ = ["ConfigError", "fail", "is_int", "is_number", "need"]
