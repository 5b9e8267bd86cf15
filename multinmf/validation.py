"""Validators of scalar parameters and memory sizes, shared by every layer.

Each check names the parameter and the value it refused, raises :class:`ParameterError` (a
``ValueError``) and returns the value in its canonical type, so callers validate and convert in
one step.
"""

from __future__ import annotations

import math
import numbers
import re
from typing import Any, Sequence

from .errors import ParameterError

#: Seeds are 32-bit: numpy's and scikit-learn's random states take no more.
MAX_SEED = 2**32 - 1

_UNITS = {"": 1, "b": 1, "k": 1 << 10, "kb": 1000, "kib": 1 << 10, "m": 1 << 20, "mb": 1000**2,
          "mib": 1 << 20, "g": 1 << 30, "gb": 1000**3, "gib": 1 << 30, "t": 1 << 40, "tib": 1 << 40}


def is_real(value: Any) -> bool:
    """True for int and float values (numpy scalars included), False for bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_choice(name: str, value: Any, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ParameterError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
    return value


def check_non_negative(name: str, value: Any) -> float:
    """``value`` as a float if it is a finite number >= 0."""
    if not (is_real(value) and math.isfinite(value) and value >= 0):
        raise ParameterError(f"{name} must be a non-negative number, got {value!r}")
    return float(value)


def check_positive(name: str, value: Any) -> float:
    """``value`` as a float if it is a finite number > 0."""
    if not (is_real(value) and math.isfinite(value) and value > 0):
        raise ParameterError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def check_unit_interval(name: str, value: Any) -> float:
    """``value`` as a float if it lies in [0, 1]."""
    check_non_negative(name, value)
    if value > 1:
        raise ParameterError(f"{name} must lie in [0, 1], got {value!r}")
    return float(value)


def check_integer(name: str, value: Any, low: int, high: int | None = None) -> int:
    """``value`` as an int if it is an integer (not a bool) in ``[low, high]``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ParameterError(f"{name} must be an integer, got {value!r}")
    if value < low:
        raise ParameterError(f"{name} must be at least {low}, got {value!r}")
    if high is not None and value > high:
        raise ParameterError(f"{name} must be at most {high}, got {value!r}")
    return int(value)


def parse_bytes(size: int | str) -> int:
    """Bytes of a memory size such as ``4GiB``, ``512MiB``, ``800KiB`` or a plain byte count."""
    if isinstance(size, numbers.Integral) and not isinstance(size, bool):
        value = int(size)
    else:
        match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(size))
        unit = match.group(2).lower() if match else None
        if match is None or unit not in _UNITS:
            raise ParameterError(f"cannot read memory size {size!r} (use e.g. 4GiB, 512MiB)")
        value = int(float(match.group(1)) * _UNITS[unit])
    if value <= 0:
        raise ParameterError(f"memory size must be positive, got {size!r}")
    return value


def format_bytes(n: float) -> str:
    """``n`` bytes in B, KiB, MiB or GiB, e.g. ``1.5 GiB``."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    raise AssertionError  # unreachable
