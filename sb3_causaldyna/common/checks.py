"""Argument checks with SB3-like messages: the parameter, the value and what is allowed."""

from __future__ import annotations

from typing import Any

import numpy as np


def check_int(name: str, value: Any, minimum: int) -> None:
    """``value`` must be an integer (not a bool) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}={value!r} must be an integer >= {minimum}")


def check_range(name: str, value: Any, low: float, high: float, allowed: str) -> None:
    """``value`` must be a number (not a bool) in ``[low, high]``; ``allowed`` says so in the message."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise ValueError(f"{name}={value!r} must be {allowed}")


__all__ = ["check_int", "check_range"]
