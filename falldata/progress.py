"""The one progress bar: done/total, rate, elapsed time, ETA and optional extra fields.

`Progress` is a rich progress bar, or a no-op when disabled (not a terminal); `counter` wraps
it as a context manager that yields advance(k). The rate counts `items` per second since the
bar started; it is usually the same count as the bar's (advance(k) adds k to both), but need
not be: `falldata generate --falls` advances the bar by falls and the rate by episodes.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Callable, Iterator


class Progress:
    """A rich progress bar showing label, bar, done/total, rate, extra fields, elapsed and ETA.

    `fields` are extra values shown after the rate as "name value" (e.g. {"falls": 0});
    `advance` and `update` take new values for them as keyword arguments.
    """

    def __init__(self, label: str, total: int, enabled: bool, completed: int = 0, unit: str = "it",
                 fields: dict | None = None):
        self.enabled = enabled
        self.items = 0
        if not enabled:
            return
        from rich.progress import (
            BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn,
        )
        from rich.progress import Progress as RichProgress

        self.fields = dict(fields or {})
        extra = [TextColumn(f"{name} {{task.fields[{name}]}}") for name in self.fields]
        self.bar = RichProgress(
            TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
            TextColumn(f"{{task.fields[rate]:.2f}} {unit}/s"), *extra,
            TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        )
        self.start = time.monotonic()
        self.task = self.bar.add_task(label, total=total, completed=completed, rate=0.0, **self.fields)
        self.bar.start()

    def advance(self, k: int = 1, items: int | None = None, **fields) -> None:
        """k more done; `items` (default k) more for the rate; new values of extra fields."""
        self.items += k if items is None else items
        if self.enabled:
            self.bar.update(self.task, advance=k, rate=self._rate(), **fields)

    def update(self, completed: int | None = None, **fields) -> None:
        """Set the done count and extra fields outright."""
        if self.enabled:
            self.bar.update(self.task, completed=completed, rate=self._rate(), **fields)

    def _rate(self) -> float:
        return self.items / max(time.monotonic() - self.start, 1e-9)

    def close(self) -> None:
        if self.enabled:
            self.bar.stop()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextmanager
def counter(label: str, total: int, enabled: bool) -> Iterator[Callable[[int], None]]:
    """Yields advance(k); shows done/total, the rate and the ETA while the block runs."""
    with Progress(label, total, enabled) as bar:
        yield bar.advance
