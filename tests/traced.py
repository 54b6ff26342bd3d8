"""The memory the memory tests measure: tracemalloc's peak above the start of one call."""

from __future__ import annotations

import tracemalloc


def traced_peak(f, *args) -> int:
    """Bytes of the largest allocation above the start while ``f(*args)`` ran (tracemalloc)."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        f(*args)
        return tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
