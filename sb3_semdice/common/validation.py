"""Type tests for constructor arguments, which Python's ``bool``-is-an-``int`` would otherwise let through."""

from __future__ import annotations

from typing import Any

import numpy as np


def is_int(value: Any) -> bool:
    """:return: Whether ``value`` is a Python or NumPy integer and not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_real(value: Any) -> bool:
    """:return: Whether ``value`` is a Python or NumPy real number (inf and NaN included) and not a bool."""
    return is_int(value) or isinstance(value, (float, np.floating))
