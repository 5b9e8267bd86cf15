"""Stage timing and progress bars (on stderr, only when asked for and stderr is a terminal)."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Any, Iterable, Iterator


class Timer:
    """Seconds per named stage; a stage entered twice adds up."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


def bar(iterable: Iterable | None = None, *, total: int | None = None, desc: str, enabled: bool,
        unit: str = "it", leave: bool = False, **options: Any) -> Any:
    """A tqdm bar on stderr, shown only when ``enabled`` and stderr is a terminal (otherwise a
    silent stand-in that still iterates); it disappears when done unless ``leave``."""
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=None if enabled else True, leave=leave,
                file=sys.stderr, **options)


@contextmanager
def progress_bar(total: int | None, desc: str, enabled: bool, unit: str = "rows") -> Iterator[Any]:
    """:func:`bar` as a context manager: closed when the block ends."""
    progress = bar(total=total, desc=desc, enabled=enabled, unit=unit)
    try:
        yield progress
    finally:
        progress.close()
