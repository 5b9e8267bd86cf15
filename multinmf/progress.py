"""Stage timing and progress bars (on stderr, only when asked for)."""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Any, Iterator


class Timer:
    """Seconds per named stage; a stage entered twice adds up."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


@contextmanager
def progress_bar(total: int, desc: str, enabled: bool, unit: str = "rows") -> Iterator[Any]:
    """A tqdm bar that disappears when done, or a silent stand-in when ``enabled`` is false."""
    from tqdm.auto import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, disable=not enabled, leave=False)
    try:
        yield bar
    finally:
        bar.close()
