"""The value checks every config reader shares, and their one-line error.

`fail(key, value, allowed)` is the form of every bad-config message: it names the key, the
value and what is allowed (`config key=value is invalid: allowed ...`).
"""

from __future__ import annotations

import math
from typing import Any


def fail(key: str, value: Any, allowed: str) -> None:
    """Raises ValueError("config {key}={value!r} is invalid: allowed {allowed}")."""
    raise ValueError(f"config {key}={value!r} is invalid: allowed {allowed}")


def is_int(v) -> bool:
    """An integer, and not a bool (YAML's `true` is no count)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_num(v) -> bool:
    """A finite int or float, and not a bool."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
