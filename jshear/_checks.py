"""Input checks that name the parameter and its allowed range."""

from __future__ import annotations

import math
import numbers

import numpy as np


def check_int(name: str, value, *, minimum=None, maximum=None) -> int:
    """`value` as an int in [minimum, maximum], else a ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        lo = "-inf" if minimum is None else minimum
        hi = "inf" if maximum is None else maximum
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {value}")
    return value


def check_float(name: str, value, *, minimum=None, maximum=None,
                min_open=False, max_open=False) -> float:
    """`value` as a finite float in the given (half-)open interval, else a ValueError."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    lo_ok = minimum is None or (value > minimum if min_open else value >= minimum)
    hi_ok = maximum is None or (value < maximum if max_open else value <= maximum)
    if not (math.isfinite(value) and lo_ok and hi_ok):
        lo = "(-inf" if minimum is None else ("(" if min_open else "[") + f"{minimum}"
        hi = "inf)" if maximum is None else f"{maximum}" + (")" if max_open else "]")
        raise ValueError(f"{name} must be finite and in {lo}, {hi}, got {value}")
    return value


def check_bool(name: str, value) -> bool:
    """`value` as a bool (True/False, numpy bools, 0/1), else a ValueError naming `name`."""
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, numbers.Integral)
                                                and value in (0, 1)):
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {value!r}")


def check_choice(name: str, value, choices) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")
    return value


def check_dtype(dtype) -> np.dtype:
    """float32 or float64 (float64 needs jax x64, which `import jshear` turns on)."""
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise ValueError(f"dtype must be float32 or float64, got {dtype!r}") from None
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64, got {dt}")
    return dt
