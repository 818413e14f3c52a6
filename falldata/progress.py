"""A rich progress bar counting work items, or a no-op when disabled (not a terminal)."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator


@contextmanager
def counter(label: str, total: int, enabled: bool) -> Iterator[Callable[[int], None]]:
    """Yields advance(k); shows done/total and the ETA while the block runs."""
    if not enabled:
        yield lambda k: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()) as bar:
        task = bar.add_task(label, total=total)
        yield lambda k: bar.advance(task, k)
