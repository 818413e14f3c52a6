"""Keep freed memory in the process while training (glibc malloc tuning, Linux only).

Each training chunk allocates a few hundred MB of activations (inputs, the GRU's
precomputed input projections [T, b, 192], outputs, gradients). glibc serves blocks above
32 MB with mmap and unmaps them on free, so every chunk faults all its pages in again;
in VMs that back memory lazily that first touch dominated: the first 4096-sequence batch
took 20-60 s instead of ~2.5 s. With mmap off and trimming off, freed blocks return to
malloc's heap and the next chunk reuses already-mapped pages. Settings are restored on exit
(memory already held stays held until the process ends; a CLI run ends right after).
"""

from __future__ import annotations

import ctypes
import ctypes.util
from contextlib import contextmanager

M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
DEFAULT_TRIM_THRESHOLD = 128 * 1024
DEFAULT_MMAP_MAX = 65536


def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "mallopt") else None
    except OSError:
        return None


@contextmanager
def keep_freed_memory():
    libc = _libc()
    if libc is None:            # not glibc (macOS, musl): nothing to tune
        yield
        return
    libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1)
    libc.mallopt(M_MMAP_MAX, 0)
    try:
        yield
    finally:
        libc.mallopt(M_MMAP_MAX, DEFAULT_MMAP_MAX)
        libc.mallopt(M_TRIM_THRESHOLD, DEFAULT_TRIM_THRESHOLD)
