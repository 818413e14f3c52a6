"""How many torch threads training uses, chunk by chunk.

The GRU runs ~250 small steps per sequence chunk, each a handful of parallel ops that end
in a barrier. On a core shared with another busy process an OpenMP thread gets
descheduled for whole time slices and every barrier waits for it. Measured on 2 cores,
s per 4096-sequence batch: idle machine 2 threads ~2.0-2.3, 1 thread ~3.5; with both
cores busy elsewhere, 2 threads 18-65 s, 1 thread ~3.5. So the thread count starts from
the cores other work leaves us, and a governor keeps timing chunks with that many threads
and with 1 thread and uses whichever is currently faster.
"""

from __future__ import annotations

import os
import time

import torch

#: Chunks between re-timings of the thread count not in use (doubling while they lose).
PROBE_EVERY = 8
MAX_PROBE_EVERY = 256


def available_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def idle_cores(sample_s: float = 0.25) -> float | None:
    """Cores left idle by other processes over `sample_s` seconds (/proc/stat; None elsewhere)."""
    def snapshot():
        with open("/proc/stat") as handle:
            values = [int(v) for v in handle.readline().split()[1:]]
        return values[3] + values[4], sum(values[:8])        # idle + iowait, total jiffies
    try:
        idle0, total0 = snapshot()
        time.sleep(sample_s)                                 # we are idle while sampling
        idle1, total1 = snapshot()
    except (OSError, ValueError, IndexError):
        return None
    if total1 <= total0:
        return None
    return (idle1 - idle0) / (total1 - total0) * (os.cpu_count() or 1)


def wanted_threads(batch_size: int) -> int:
    """One thread per 512 sequences of a batch, up to the usable cores.

    Below a few hundred rows the per-step work ([batch, 64] x [64, 192]) is too small to split.
    """
    return min(available_threads(), max(1, batch_size // 512))


def default_threads(batch_size: int) -> int:
    """wanted_threads, but no more than the core we run on plus the cores idle right now."""
    wanted = wanted_threads(batch_size)
    if wanted == 1:
        return 1
    idle = idle_cores()
    return wanted if idle is None else max(1, min(wanted, 1 + int(idle + 0.25)))


class ThreadGovernor:
    """Sets torch's thread count before each chunk of a batch from its measured time per step.

    Two candidates, `max_threads` and 1 thread, starting from `start`. Nothing is scored
    until `warm()` (call it after the first batch, whose chunks mostly pay page faults).
    Then the other candidate is timed once, every chunk runs on the candidate with the
    lower latest score (s per padded step), and the other is re-timed on one chunk every
    `interval` chunks: 8 at first, doubled (up to 256) each time the re-timing loses, back
    to 8 when it wins. So a load change is followed within a few chunks, and probing 2
    threads on a busy machine (~10x slower) costs a chunk now and then, not a batch.
    """

    def __init__(self, max_threads: int, adaptive: bool = True, start: int | None = None,
                 probe_every: int = PROBE_EVERY):
        max_threads = max(1, max_threads)
        self.candidates = [max_threads, 1] if adaptive and max_threads > 1 else [max_threads]
        self.current = start if start in self.candidates else max_threads
        self.latest: dict[int, float] = {}       # threads -> latest seconds per padded step
        self.scoring = False
        self.first_interval = self.interval = probe_every
        self.since_probe = 0
        self.probing = False
        self.previous = torch.get_num_threads()

    def __enter__(self) -> "ThreadGovernor":
        torch.set_num_threads(self.current)
        return self

    def __exit__(self, *exc) -> None:
        torch.set_num_threads(self.previous)

    def warm(self) -> None:
        self.scoring = len(self.candidates) > 1

    def record(self, seconds: float, steps: int) -> None:
        """Score the chunk that just ran on `self.current` threads and pick the next count."""
        if not self.scoring or steps <= 0:
            return
        self.latest[self.current] = seconds / steps
        untried = [t for t in self.candidates if t not in self.latest]
        best = min(self.latest, key=self.latest.get)
        if self.probing:
            self.probing = False
            won = best == self.current
            self.interval = self.first_interval if won else min(2 * self.interval, MAX_PROBE_EVERY)
        if untried:
            self.current, self.probing = untried[0], True
        else:
            self.since_probe += 1
            if self.since_probe >= self.interval:
                self.since_probe = 0
                self.current, self.probing = next(t for t in self.candidates if t != best), True
            else:
                self.current = best
        torch.set_num_threads(self.current)
