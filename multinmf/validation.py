"""Validators of scalar parameters and memory sizes, shared by every layer.

Each check names the parameter and the value it refused, raises :class:`ParameterError` (a
``ValueError``) and returns the value in its canonical type, so callers validate and convert in
one step.
"""

from __future__ import annotations

import math
import numbers
import re
from decimal import Decimal
from typing import Any, Sequence

from .errors import ParameterError

#: Seeds are 32-bit: numpy's and scikit-learn's random states take no more.
MAX_SEED = 2**32 - 1

#: Memory-size units (case-insensitive): kB ... TB are powers of 1000; KiB ... TiB and the bare
#: letters k ... t are powers of 1024.
_UNITS = {"": 1, "b": 1,
          **{f"{p}b": 1000**n for n, p in enumerate("kmgt", 1)},
          **{f"{p}ib": 1024**n for n, p in enumerate("kmgt", 1)},
          **{p: 1024**n for n, p in enumerate("kmgt", 1)}}

#: The largest memory size accepted (1 EiB); anything above is a typo, not a budget.
MAX_MEMORY_BYTES = 1 << 60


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
    """Bytes of a memory size such as ``4GiB``, ``4GB``, ``512MiB``, ``800kB`` or a plain byte count.

    Units are those of ``_UNITS`` (kB ... TB decimal, KiB ... TiB binary); the size must lie in
    [1 byte, 1 EiB].
    """
    if isinstance(size, numbers.Integral) and not isinstance(size, bool):
        value = int(size)
    else:
        match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(size))
        unit = match.group(2).lower() if match else None
        if match is None or unit not in _UNITS:
            raise ParameterError(f"cannot read memory size {_shown(size)} (use e.g. 4GiB, 4GB, 512MiB)")
        value = int(Decimal(match.group(1)) * _UNITS[unit])  # exact, whatever the number of digits
    if value <= 0:
        raise ParameterError(f"memory size must be positive, got {_shown(size)}")
    if value > MAX_MEMORY_BYTES:
        raise ParameterError(f"memory size {_shown(size)} is more than 1 EiB")
    return value


def _shown(value: Any, limit: int = 40) -> str:
    """``repr(value)``, shortened to about ``limit`` characters for messages."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit - 5]}...{text[-2:]}"


def format_bytes(n: float, round_up: bool = False) -> str:
    """``n`` bytes in B, KiB, MiB or GiB, e.g. ``1.5 GiB``; ``round_up`` for an amount needed, so
    that the figure shown is enough."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            if unit == "B":
                return f"{math.ceil(n) if round_up else int(n)} B"
            return f"{math.ceil(n * 10) / 10 if round_up else n:.1f} {unit}"
        n /= 1024
    raise AssertionError  # unreachable
