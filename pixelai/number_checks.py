"""Checks of numeric arguments: Python's and numpy's numbers alike (np.int64(5) is an int), bools refused."""

from __future__ import annotations

import math
import numbers
from dataclasses import fields

import numpy as np


def nonnegative(value, name: str, unit: str) -> float:
    """value as a float if it is a finite real >= 0 (not a bool); else ValueError naming it."""
    if not is_real(value) or not (math.isfinite(value) and value >= 0):
        raise ValueError(f"Expected {name} >= 0 ({unit}); got {value!r}")
    return float(value)


def positive(value, name: str, unit: str) -> float:
    """value as a float if it is a finite real > 0 (not a bool); else ValueError naming it."""
    if not is_real(value) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"Expected {name} > 0 ({unit}); got {value!r}")
    return float(value)


def nonnegative_int(value, name: str, unit: str) -> int:
    """value if it is an int >= 0 (not a bool); else ValueError naming it."""
    if not is_int(value) or value < 0:
        raise ValueError(f"Expected {name} an int >= 0 ({unit}); got {value!r}")
    return int(value)


def is_real(value) -> bool:
    """A real number, Python's or numpy's (np.float32(2.0) is one), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def is_int(value) -> bool:
    """An integer, Python's or numpy's (np.int64(5) is one), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def check_number_fields(config) -> None:
    """ValueError unless every field of the dataclass `config` annotated int holds a Python int and
    every one annotated float a real number (bools refused): a string or None there would otherwise
    fail later in a comparison or give a wrong count. Int fields stay Python ints, for JSON."""
    for field in fields(config):
        value = getattr(config, field.name)
        kind = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", "")
        if kind == "int" and (isinstance(value, bool) or not isinstance(value, int)):
            raise ValueError(f"Expected {field.name} a Python int; got {value!r}")
        if kind == "float" and not (is_real(value) and math.isfinite(value)):
            raise ValueError(f"Expected {field.name} a finite real number; got {value!r}")
