"""The value checks every config reader shares, and their one-line error.

`fail(key, value, allowed)` is the form of every bad-config message: it names the key, the
value and what is allowed (`config key=value is invalid: allowed ...`).
"""

from __future__ import annotations

import math
from typing import Any


class BadValue(ValueError):
    """`fail`'s error: its message, and the key, value and what is allowed apart (so that a
    reader can name where the value came from: a file, or a command-line flag)."""

    def __init__(self, key: str, value: Any, allowed: str):
        super().__init__(f"config {key}={value!r} is invalid: allowed {allowed}")
        self.key, self.value, self.allowed = key, value, allowed


def fail(key: str, value: Any, allowed: str) -> None:
    """Raises BadValue, a ValueError("config {key}={value!r} is invalid: allowed {allowed}")."""
    raise BadValue(key, value, allowed)


def is_int(v) -> bool:
    """An integer, and not a bool (YAML's `true` is no count)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_num(v) -> bool:
    """A finite int or float, and not a bool."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
